# Beyond the study: the rig as it would be built. From rest upright, the cart is pushed with 5 N
# for 0.1 s at t = 0.5 s (an impulse of 0.5 N s, inside the integration); the encoders measure
# only the cart and the two angles, with Gaussian noise (1 mm, 0.1 deg, 0.1 deg); a steady-state
# Kalman filter on the design model estimates the full state, and every controller acts on that
# estimate; and the real upper link is 10 % heavier (0.22 kg) than the model the controllers are
# designed on. Metrics are of the true state. Units: SI; angles in rad unless the key ends in _deg.
#
# The MPC is the study's own formulation (paper-case1: N = 150, Nu = 3, hold tail, |u| <= 12 N,
# no cart bound), so its explicit law is cheap to build (a few tens of regions).
#
# What the noise costs (measured, seed 0): with the push alone the LQR's theta1 peaks at 4.6 deg
# and the MPC's at 1.3 deg; with the noise and the heavier link, 9.5 deg and 5.0 deg, and the
# MPC's cart (its formulation weighs the cart lightly and settles it slowly) wanders to 0.44 m.
# The heavier link alone changes the peaks by less than 0.3 deg: the noise is what matters here.
# `stabilized` (every state within 1e-3 at the end) cannot hold under noise -- the true state
# keeps a noise-driven jitter -- so the expectations bound the peaks instead.

name: robust-push
description: >-
  From rest, a 5 N push on the cart for 0.1 s at 0.5 s; cart, theta1, theta2 measured with
  noise (1 mm, 0.1 deg, 0.1 deg) and a Kalman estimate; the true upper link 10 % heavier.

sample_time: 0.005           # s

mpc:                         # the study's formulation (section 5)
  horizon: 150               # N
  control_horizon: 3         # Nu
  tail: hold
  input_bounds: [-12, 12]    # N

regions:
  box: {cart: 1.0, theta1: 0.5, theta2: 0.5, cart_velocity: 2, theta1_rate: 5, theta2_rate: 5}
  tolerance: 1.0e-9          # as paper-case1 (its closed loops leave |cart| <= 0.5 m: 1.0)
  outside: mpc               # outside the partition: the exact online QP

simulation:
  duration: 10.0             # s
  initial_state: {}          # at rest, upright
  disturbances:
    - time: 0.5              # s: the push starts
      force: 5.0             # N on the cart, towards +cart
      duration: 0.1          # s: held over [0.5, 0.6), switched inside the RK4 steps

true_plant:                  # the simulated plant; the controllers are designed on `plant`
  link2_mass: 0.22           # kg: the model's 0.2 kg + 10 %

measurement:
  states: [cart, theta1, theta2]               # encoders: positions, not rates
  noise: {cart: 0.001, theta1_deg: 0.1, theta2_deg: 0.1}   # standard deviations (m, deg)
  seed: 0                    # the same noise for every controller
  estimator: kalman          # steady-state Kalman filter on the design model
  process_noise: 1.0         # N: the force noise the filter assumes (the push is 5 N for 20
                             # samples). Of 0.2, 0.5, 1, 2 and 5 N, 1 and 2 N give the smallest
                             # estimate errors (theta1 0.052 deg, its rate 3.6 deg/s, for
                             # both); 0.2 N trusts the model so much that the LQR falls after
                             # the push, 5 N follows the noise (theta1 rate 5.8 deg/s)

controllers: [lqr, mpc, empc]

expectations:
  # Nothing falls, and the cart stays on the 1 m track (lqr 0.17 m, mpc and empc 0.44 m).
  - lqr.theta1_peak_deg <= 15        # 9.5 deg
  - mpc.theta1_peak_deg <= 10        # 5.0 deg
  - empc.theta1_peak_deg <= 10
  - lqr.cart_limit_held == true
  - mpc.cart_limit_held == true
  - empc.cart_limit_held == true
  # The estimate is better than the raw measurements it is made from (1 mm, 0.1 deg).
  - lqr.estimate_rms_error_cart_m <= 0.001       # 0.5 mm
  - mpc.estimate_rms_error_theta1_deg <= 0.1     # 0.05 deg
  - mpc.estimate_rms_error_theta2_deg <= 0.1     # 0.03 deg
  - empc.estimate_rms_error_theta1_deg <= 0.1
  # The explicit law is the online QP's, at the estimates the controllers saw too.
  - verify.max_du <= 1e-6
