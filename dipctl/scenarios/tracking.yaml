# Cart setpoint tracking with an input-rate limit (issue #16): the study's plant, weights and
# horizons (N = 150, Nu = 3), |u| <= 12 N, |u_k - u_(k-1)| <= 0.5 N per step, and a hard cart
# bound |cart| <= 0.5 m on every predicted step (K = N = 150: the explicit build takes ~20 s
# here, 85 regions at tolerance 1e-3, so no step needs leaving out). The cart is moved
# 0 -> 0.3 m at 1 s and back to 0 at 5 s. The MPC penalises x - r e_cart (any cart position with
# the links upright at rest is an equilibrium); the LQR tracks by u = -K (x - r e_cart).
# The tail is lqr, not the study's hold: with hold (and Nu = 3) the MPC overshoots the setpoint
# by 0.15 m and is still 22 mm from it at 8 s; with the LQR tail it ends within 0.05 mm.
# The explicit law's parameter is theta = (x - r e_cart, r, u_prev), 8 dimensions: the cart
# bound's right-hand side depends on the setpoint r, the rate limit's on the previous input.
# Units: SI; angles in rad unless the key ends in _deg.

name: tracking
description: >-
  Cart setpoint tracking: 0 -> 0.3 m at 1 s, back to 0 at 5 s, with |u| <= 12 N,
  |du| <= 0.5 N per step and |cart| <= 0.5 m on every predicted step.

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
  tail: lqr                  # inputs after Nu follow the LQR (the study holds the last move)
  input_bounds: [-12, 12]    # N, eq. 39b
  tail_input_bounds: false   # (only meaningful for tail: lqr)
  cart_bounds: [-0.5, 0.5]   # eq. 39a, hard (on x - r e_cart + r: the bound is on the cart)
  cart_bound_steps: null     # K = N: every predicted step 1..150
  cart_constraint: hard      # hard: the law is defined only where the QP is feasible
  soft_penalty: 1.0e4        # (unused without a soft cart bound)
  input_rate_bound: 0.5      # |u_k - u_(k-1)| <= 0.5 N per step on the Nu free moves
  terminal_weight: dare      # x_N'P x_N, P from the DARE (the study's); or q
  terminal_set: none         # no terminal constraint (or lqr_admissible)

regions:                     # explicit partition over theta = (x - r e_cart, r, u_prev)
  box:                       # b means [-b, b]; the state part is x - r e_cart
    cart: 0.5                # m (cart minus setpoint)
    theta1: 0.2              # rad
    theta2: 0.2              # rad
    cart_velocity: 1         # m/s
    theta1_rate: 2           # rad/s
    theta2_rate: 2           # rad/s
    setpoint: [-0.3, 0.3]    # m: one partition serves every setpoint in this range
    previous_input: [-12, 12]  # N: the input bounds
  tolerance: 1.0e-3          # drop thinner regions (Chebyshev radius, box scaled to [-1, 1]);
                             # at 1e-4 the build passes 1,270 regions in 100 s
  max_regions: 100000        # stop the build beyond this many regions
  time_limit: 600            # s
  outside: mpc               # outside the partition: the exact online QP

simulation:
  duration: 8.0              # s
  substeps: 1                # RK4 sub-steps per sample
  initial_state: {}          # at rest, upright, at 0
  disturbances: []           # none
  setpoints:                 # cart setpoint (m) from `time` (s) on; 0 before the first entry
    - {time: 1.0, cart: 0.3}
    - {time: 5.0, cart: 0.0}

controllers: [lqr, mpc, empc]

expectations:
  - mpc.cart_final_error_m <= 0.001     # m: within 1 mm of the setpoint at 8 s
  - empc.cart_final_error_m <= 0.001
  - mpc.du_peak <= 0.5                  # N per step: the rate limit held by the applied input
  - empc.du_peak <= 0.5
  - mpc.cart_limit_held == true
  - mpc.unsolved_steps == 0
  - empc.stabilized == true
  - empc.cart_peak_m == mpc.cart_peak_m within 1e-6   # m: the explicit law is the online QP's
