# The composition root: one option per group. An experiment (experiment=NAME, or +experiment=NAME)
# overrides them; experiment=T where sweeps/T.yaml is a table runs that table (sqil_exp/__main__.py).
defaults:
  - base_config
  - env: dmc/cartpole_balance
  - expert: sac
  - demos: default
  - policy: mlp
  - quantizer: w4a4
  - method: sqil
  - saliency: gaussian
  - trainer: cpu
  - eval: default
  - _self_
  - experiment: null

seed: 0
cache_dir: ${oc.env:SQIL_CACHE,.cache}

hydra:
  run:
    dir: runs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${env.name}_${method.name}_s${seed}_${pid:}   # pid: two runs started in one second never share a folder
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}_${pid:}
    subdir: ${env.name}/${hydra.job.override_dirname}
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [env, experiment, stop_after, hydra/launcher, hydra.launcher.n_jobs, trainer.threads]   # env: the folder above; the rest change no result
  job_logging:
    handlers:
      file:
        filename: ${hydra.runtime.output_dir}/run.log
