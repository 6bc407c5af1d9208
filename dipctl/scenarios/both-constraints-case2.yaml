# Both constraints (issue: beyond the study). Case study 2 (study section 6, Fig. 5)
# The study's own formulation: Table 1 plant, Ts = 5 ms, Bryson weights (eq. 36-38), N = 150,
# Nu = 3, input bound |u| <= 12 (eq. 39b) AND the cart bound |cart| <= 0.5 m (eq. 39a) on every
# predicted state, hard: the problem the study could not solve.
# Every section is written out so that this file doubles as an example of the format
# (docs/scenario-format.md). Units: SI; angles in rad unless the key ends in _deg.

name: both-constraints-case2
description: >-
  Both constraints (|u| <= 12 and |cart| <= 0.5 m on the prediction, hard).
  Case study 2 (study section 6, Fig. 5):
  stabilise from x0 = [0.05 m, -3 deg, 4 deg, 0, 0, 0].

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
  cart_bounds: [-0.5, 0.5]   # eq. 39a, hard, on every predicted state k = 1..N (the study dropped it)
  cart_bound_steps: null     # (all predicted steps if cart_bounds were given)
  cart_constraint: hard      # hard: the law is defined only where the QP is feasible
  soft_penalty: 1.0e4        # (unused without a soft cart bound)
  input_rate_bound: null     # |u_k - u_(k-1)| <= this (N per step); null: none
  terminal_weight: dare      # x_N'P x_N, P from the DARE (the study's); or q
  terminal_set: none         # no terminal constraint (or lqr_admissible)

regions:                     # explicit partition (the study reports 19 regions)
  box:                       # b means [-b, b]
    cart: 0.5                # m
    theta1: 0.5              # rad
    theta2: 0.5              # rad
    cart_velocity: 2         # m/s
    theta1_rate: 5           # rad/s
    theta2_rate: 5           # rad/s
  tolerance: 1.0e-3          # drop thinner regions (Chebyshev radius, box scaled to [-1, 1]);
                             # ~100,000 slivers are thinner than this (docs/constraints.md)
  max_regions: 100000        # stop the build beyond this many regions
  time_limit: 600            # s
  outside: mpc               # outside the partition: the exact online QP

simulation:                  # section 6: RK4 on the nonlinear plant, T = 10 s
  duration: 10.0             # s
  substeps: 1                # RK4 sub-steps per sample
  initial_state:             # x(0); components not given are 0
    cart: 0.05               # m
    theta1_deg: -3           # deg
    theta2_deg: 4            # deg
  disturbances: []           # none in this case
  setpoints: []              # cart setpoints ({time, cart}); 0 m throughout

# The explicit law of this problem (306 constraint rows, about 1,680 regions) takes about a
# minute to build on two cores; it is cached in regions_cache/ after the first run.
true_plant: null             # the simulated plant is `plant`: no model mismatch (as in the study)

measurement:                 # the controllers see the true state (full-state feedback, the study)
  states: [cart, theta1, theta2, cart_velocity, theta1_rate, theta2_rate]
  noise: {}                  # standard deviations per measured state; none
  seed: 0
  estimator: true_state      # or kalman (needs noise > 0 on every measured state)
  process_noise: 1.0         # N, the Kalman design's force noise (unused with true_state)

controllers: [lqr, mpc, empc]

# Checked by `dipctl compare`. This case loses feasibility by design: with the study's hold
# tail the hard QP becomes infeasible within the first steps from this start (the study's own
# finding, "feasibility was lost"); the online and the explicit MPC then both apply the soft QP
# (the exact penalty) and count the step, and the pendulum still falls.
expectations:
  - mpc.infeasible_steps > 0                       # the hard QP loses feasibility, and says so
  - empc.infeasible_steps == mpc.infeasible_steps  # the explicit MPC is the online one there too
  - mpc.unsolved_steps == 0                        # every step got an answer (hard or soft)
