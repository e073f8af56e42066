# NoCrash-dense with a train town of four layouts (env.train_towns): the default's gently winding 4-lane
# road, a 3-lane and a 5-lane one, and bends up to the new town's curvature; an episode plays layout
# (seed // 4) mod 4, so with the four weathers every pairing recurs. The new town stays the 3-lane,
# 4 m / 400 m road, a layout none of them is (max heading 3.6 deg; here 2.2, 2.4, 3.0 and 4.0 deg).
defaults:
  - /env/highway/nocrash_dense@_here_
  - _self_
name: highway_varied
train_towns:
  - {lanes: 3, amplitude: 2.0, wavelength: 300.0}
  - {lanes: 5, amplitude: 5.0, wavelength: 600.0}
  - {lanes: 3, amplitude: 5.0, wavelength: 450.0}
