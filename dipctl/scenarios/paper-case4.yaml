# Case study 4 (study section 6, Fig. 7)
# The study's own formulation: Table 1 plant, Ts = 5 ms, Bryson weights (eq. 36-38), N = 150,
# Nu = 3, input bound |u| <= 12 only (eq. 39b; the cart bound 39a is left out, as in the study).
# Every section is written out so that this file doubles as an example of the format
# (docs/scenario-format.md). Units: SI; angles in rad unless the key ends in _deg.

name: paper-case4
description: >-
  Case study 4 (study section 6, Fig. 7):
  from rest at the origin, an external push moves the cart to 0.1 m at t = 0.5 s,
  whatever the state.

plant:                       # study section 2, Table 1
  cart_mass: 0.4             # m (kg)
  link1_mass: 0.2            # m1, lower link (kg)
  link2_mass: 0.2            # m2, upper link (kg)
  link1_length: 0.5          # L1 (m); uniform rod, centre of mass at L1/2
  link2_length: 0.5          # L2 (m)
  cart_friction: 0.003       # v1 (N s/m)
  link1_damping: 0.002       # v2 (N m s/rad)
  link2_damping: 0.002       # v3 (N m s/rad)
  gravity: 9.81              # g (m/s^2)
  damping: absolute          # link damping on the absolute angle rates, as in the study's eq. 18

sample_time: 0.005           # Ts (s): "sampled at a rate of 5 ms" (section 5)

weights:                     # Bryson's rule, eq. 36-37:
                             #   q_i = beta_i^2 / x_i,max^2, r = gamma^2 / u_max^2
  bryson:
    state_max:               # x_i,max (section 5)
      cart: 0.5              # m
      theta1_deg: 360        # deg (2 pi rad)
      theta2_deg: 360        # deg (2 pi rad)
    state_share:             # beta_i^2, summing to 1 (eq. 37); velocities and rates get 0
      cart: 0.25
      theta1: 0.375
      theta2: 0.375
    input_max: 12            # u_max (N; the study says 12 V and applies it as a force)
    input_share: 1.0         # gamma^2
  # => Q = diag(1, 0.0095, 0.0095, 0, 0, 0) (the study rounds to 0.01, eq. 38), R = 1/144

mpc:                         # section 5
  horizon: 150               # N (steps of Ts)
  control_horizon: 3         # Nu (free moves)
  tail: hold                 # inputs after Nu hold the last free move
  input_bounds: [-12, 12]    # N, eq. 39b
  tail_input_bounds: false   # (only meaningful for tail: lqr)
  cart_bounds: null          # eq. 39a (-0.5 m .. 0.5 m) is not imposed in the study
  cart_bound_steps: null     # (all predicted steps if cart_bounds were given)
  cart_constraint: hard      # (unused without cart_bounds)
  soft_penalty: 1.0e4        # (unused without a soft cart bound)
  input_rate_bound: null     # |u_k - u_(k-1)| <= this (N per step); null: none
  terminal_weight: dare      # x_N'P x_N, P from the DARE (the study's); or q
  terminal_set: none         # no terminal constraint (or lqr_admissible)

regions:                     # explicit partition (the study reports 19 regions)
  box:                       # b means [-b, b]
    cart: 1.0                # m; the study's box is 0.5, but its closed loops leave it
                             # (cases 1, 2: 0.53 m, 0.73 m): 1.0 covers all four (25 regions)
    theta1: 0.5              # rad
    theta2: 0.5              # rad
    cart_velocity: 2         # m/s
    theta1_rate: 5           # rad/s
    theta2_rate: 5           # rad/s
  tolerance: 1.0e-9          # keep regions thicker than this (Chebyshev radius, box scaled to
                             # [-1, 1]); 1e-9 gives the study's 19 regions, 1e-6 gives 17
  max_regions: 100000        # stop the build beyond this many regions
  time_limit: 600            # s
  outside: mpc               # outside the partition: the exact online QP

simulation:                  # section 6: RK4 on the nonlinear plant, T = 10 s
  duration: 10.0             # s
  substeps: 1                # RK4 sub-steps per sample
  initial_state: {}          # x(0) = 0: every component 0
  disturbances:              # at `time`, set the listed components; the others keep their values
    - time: 0.5              # s
      set:
        cart: 0.1            # m (the caption of Fig. 7 says 0.01 m; its text says 0.1 m)
  setpoints: []              # cart setpoints ({time, cart}); 0 m throughout

true_plant: null             # the simulated plant is `plant`: no model mismatch (as in the study)

measurement:                 # the controllers see the true state (full-state feedback, the study)
  states: [cart, theta1, theta2, cart_velocity, theta1_rate, theta2_rate]
  noise: {}                  # standard deviations per measured state; none
  seed: 0
  estimator: true_state      # or kalman (needs noise > 0 on every measured state)
  process_noise: 1.0         # N, the Kalman design's force noise (unused with true_state)

controllers: [lqr, mpc, empc]   # LQR, the online MPC and the explicit MPC (the study compares LQR and eMPC)

# What the study claims for this case (section 6). They are checked by `dipctl compare` and shown
# with the results; they fail where our reproduction differs from the study (its formulation is
# slow to settle). Without --check a failed expectation does not change the exit code.
expectations:
  - empc.stabilized == true                     # the explicit MPC stabilises the pendulum
  - empc.cart_limit_held == true                # |cart| <= 0.5 m throughout
  - empc.u_peak <= 12                           # N, the input bound (eq. 39b)
  - empc.cart_peak_m <= lqr.cart_peak_m         # eMPC moves the cart less than LQR
  - empc.cart_settling_s <= lqr.cart_settling_s # and settles faster
