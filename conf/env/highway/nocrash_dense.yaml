# NoCrash-dense on highway-env: train town = a straight 4-lane highway, new town = a winding 3-lane
# one; train weather = highway-env's default rendering, new weather = other colour weights, lower
# contrast, brighter, sensor noise. Traffic: 30 vehicles at 1.5x highway-env's default density.
defaults:
  - /env/highway_schema@_here_
  - _self_
name: highway
vehicles: 30
density: 1.5
policy_frequency: 5
simulation_frequency: 10
route_length: 500.0
max_steps: 150          # 30 s for 500 m: the route needs an average of 60 km/h
target_speed: 30.0
image: [128, 64]
stack: 4
scaling: 1.75
train_town: {lanes: 4, amplitude: 0.0, wavelength: 400.0}
new_town: {lanes: 3, amplitude: 4.0, wavelength: 400.0}
train_weather: {grey_weights: [0.2989, 0.5870, 0.1140], contrast: 1.0, brightness: 0.0, noise_std: 0.0}
new_weather: {grey_weights: [0.1, 0.2, 0.7], contrast: 0.6, brightness: 10.0, noise_std: 6.0}
conditions: [tt, tn, nt, nn]
demo_condition: tt
