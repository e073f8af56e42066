# The paper's protocol: 3 evaluation rounds; 10 episodes each, or on LIBERO one episode from each of
# the suite's 50 fixed initial states per task (OpenVLA's protocol).
defaults:
  - default
  - _self_
episodes: ${oc.select:env.init_states,10}
seeds: 3
