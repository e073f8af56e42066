defaults:
  - /schema/demos/schema@_here_
  - _self_
episodes: 10     # N expert episodes (DMC: 1000 steps each)
seed: 1000
path: null
