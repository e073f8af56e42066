# LIBERO: a scripted expert on privileged simulator state (object poses and geometry, the BDDL goal)
# with LIBERO's OSC_POSE controller; its record per task is measured without cameras.
defaults:
  - /schema/expert/scripted@_here_
  - _self_
eval_episodes: 2
