# NoCrash-dense on highway-env: train town = a gently winding 4-lane highway, new town = a 3-lane one
# winding more tightly (as NoCrash's two towns differ in layout, not in the kind of road: a policy trained
# on a straight road alone left even these ~2-4 degree bends). Weathers, as NoCrash's four training
# and two new ones: looks of the rendered frame (RGB-to-grey weights, contrast, brightness, sensor
# noise); an episode plays weather (seed mod count), so the demos and every evaluation cycle through them. Traffic: 30 vehicles at 1.5x highway-env's density.
defaults:
  - /schema/env/highway@_here_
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
train_town: {lanes: 4, amplitude: 3.0, wavelength: 500.0}   # sine lanes: heading within +-2.2 degrees
new_town: {lanes: 3, amplitude: 4.0, wavelength: 400.0}     # +-3.6 degrees
train_weathers:
  - {grey_weights: [0.2989, 0.5870, 0.1140], contrast: 1.0, brightness: 0.0, noise_std: 0.0}     # highway-env's default
  - {grey_weights: [0.40, 0.45, 0.15], contrast: 0.85, brightness: -20.0, noise_std: 2.0}        # dusk
  - {grey_weights: [0.25, 0.50, 0.25], contrast: 0.80, brightness: 15.0, noise_std: 3.0}         # overcast
  - {grey_weights: [0.20, 0.60, 0.20], contrast: 1.15, brightness: -5.0, noise_std: 5.0}         # rain
new_weathers:
  - {grey_weights: [0.10, 0.20, 0.70], contrast: 0.60, brightness: 10.0, noise_std: 6.0}
  - {grey_weights: [0.60, 0.30, 0.10], contrast: 0.70, brightness: -25.0, noise_std: 4.0}
# The expert's lateral controller at 5 Hz: faster than 0.4 s / 1.0 s so it recovers from the demos' noise,
# with the heading reference's offset capped so its lane changes stay gentle (scripts/highway_navigator.py).
navigator: {tau_heading: 0.3, tau_lateral: 0.6, max_heading: 0.12}
conditions: [tt, tn, nt, nn]
demo_condition: tt
