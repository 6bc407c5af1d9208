# CI example: from rest, the cart is pushed to 0.1 m at t = 0.5 s (as the study's case 4), 2 s.
# Every expectation here holds; `dipctl compare scenarios/ci-example/*.yaml --check` exits 0.

name: ci-push-short
description: a push of the cart to 0.1 m at t = 0.5 s, LQR, online MPC and explicit MPC, 2 s

simulation:
  duration: 2.0              # s
  initial_state: {}
  disturbances:
    - time: 0.5
      set: {cart: 0.1}       # m

controllers: [lqr, mpc, empc]

expectations:
  - empc.cart_limit_held == true
  - mpc.cart_limit_held == true
  - lqr.cart_limit_held == true
  - empc.cart_peak_m <= 0.12                    # m
  - empc.outside_partition_steps == 0           # the state stays inside the partition
  - mpc.unsolved_steps == 0                     # every online QP solved
  - empc.theta1_peak_deg <= lqr.theta1_peak_deg # gentler on the links than LQR here
  - empc.u_peak <= lqr.u_peak
  - empc.step_time_mean_us <= 50000             # timing: generous, it varies between machines
