# fj default configuration: the Section 5 plant, y_d = sin 2t, M1 (EFTPF + ISTD) made
# hardware-grade (docs/hardware.md, "The hardware-grade controller"): the paper's rho
# (rho0 = 1, rho_inf = 0.02, alpha = 2, T1 = 0.5 s) and a 100 N m actuator; the law tracks a
# reference blended from the measured state into y_d by T1 (bumpless start, no refused
# start); the bound widens while saturation threatens it and returns after; the eps1-eps2
# coupling is normalised (a link stiffness kappa independent of rho) and the gains, the
# differentiator speed R and the estimator's k were chosen on the sampled-loop analysis with
# delay, derived velocity and encoder resolution (fj_control.sim.margins) and confirmed by
# the robustness matrix (fj-robustness). The paper's literal set is config/paper.yaml.
# Override files (config/scenario_*.yaml, config/method_*.yaml) change one aspect; later
# files win.
/**:
  ros__parameters:
    rate_hz: 1000.0            # control period 1 ms, the node graph's timer rate
    link_joint: fj_link
    motor_joint: fj_motor
    nominal:                   # what the estimator and controller know (Eq.(3))
      link_inertia: 0.45       # I_m, kg m^2
      motor_inertia: 0.062     # J_m, kg m^2
      stiffness: 15.0          # K_m, N m/rad

plant:
  ros__parameters:
    link_inertia: 0.495        # I = 1.1 I_m (Section 5: delta1 contains 0.1 I_m q'')
    motor_inertia: 0.0682      # J = 1.1 J_m
    stiffness: 16.5            # K = 1.1 K_m
    gravity_torque: 5.0        # mgl in 1/2 mgl sin q, N m
    link_coulomb: 0.1          # 0.1 sgn(q'), N m
    motor_coulomb: 0.1         # 0.1 sgn(theta'), N m
    link_viscous: 0.0
    motor_viscous: 0.0
    torque_limit: 0.0          # no actuator limit in the simulated plant
    substeps: 4                # RK4 steps of 0.25 ms per control period
    link_disturbance:          # d1 = 0.1 sin t
      sine_amplitudes: [0.1]
      sine_frequencies: [1.0]
      sine_phases: [0.0]
    motor_disturbance:         # d2 = 0.1 sin t
      sine_amplitudes: [0.1]
      sine_frequencies: [1.0]
      sine_phases: [0.0]
    # Hardware models (docs/hardware.md); these defaults are the ideal hardware.
    sensors:
      encoder_counts: 0        # counts per revolution (0: no quantisation)
      motor_encoder_counts: 0  # per motor-shaft revolution (0: encoder_counts)
      gear_ratio: 1.0          # motor-shaft turns per turn of theta
      velocity: measured       # or backward_difference, filtered_difference,
                               # tracking_differentiator (derived from the position)
      velocity_cutoff: 100.0   # filtered_difference, Hz
      velocity_td_speed: 600.0 # tracking_differentiator: ISTD R, 1/s
      velocity_td_substeps: 2
      position_noise_std: 0.0
      velocity_noise_std: 0.0
      seed: 2
    actuator:                  # saturation is torque_limit above
      rate_limit: 0.0          # N m/s (0: none)
      time_constant: 0.0       # first-order torque response, s (0: instantaneous)
    timing:                    # offline only: sample-to-command timing of fj-simulate
      delay: 0.0               # fixed, s
      jitter_median: 0.0       # lognormal random part: median and p99, s (0: none)
      jitter_p99: 0.0
      stall_interval: 0.0      # mean time between controller stalls (Poisson), s (0: none)
      stall_duration: 0.0      # s
      lost_state_probability: 0.0
      lost_command_probability: 0.0
      seed: 3

estimator:
  ros__parameters:
    filter_constant: 0.07      # k of Eq.(5), s; paper: 0.01 (its velocity gain I_m/k is noise)
    filter_initialization: measurement

controller:
  ros__parameters:
    method: ppc
    k1: 1.0                    # paper: 2
    k2: 10.0                   # paper: 5
    k3: 1.5                    # paper: 15
    k4: 6.0                    # paper: 10
    torque_limit: 100.0        # a realistic actuator for this joint
    coupling: normalised       # kappa rho^2 Gamma eps1 in Eq.(33); paper: eps1 Gamma
    coupling_stiffness: 400.0  # kappa, N m/rad
    motor_coupling: 0.1        # c2, the K_m eps2 term of Eq.(39); paper: 1
    torque_coupling: 0.05      # c3, the eps3 term of Eq.(43); paper: 1
    motor_feedforward: 1.0     # c4, share of J_m lambda3_dot in Eq.(43)
    reference_blend: nonic     # bumpless start from the measured state (core.blend)
    blend_time: 0.5            # s, = T1: after T1 the law tracks y_d itself
    reference_jump: 0.005      # rad: a jump of y_d starts a new blend
    bound_widening: saturation # the bound widens while saturation threatens it
    widening_rate: 50.0        # 1/s per unit of overshoot
    widening_return_time: 0.5  # s back to the prescribed rho
    widening_max_ratio: 0.9
    widening_trigger: 0.5
    bound_exit: restart
    start_rates: measured      # virtual-control rates at a (re)start: from the measured state
    restart_limit: 0           # restarts within restart_window that make a fault (0: off)
    restart_window: 1.0        # s
    fault_reaction: hold       # collocated low-gain hold (core.hold), or zero
    hold_stiffness: 4.0        # N m/rad
    hold_damping: 2.5          # N m s/rad
    hold_torque_limit: 20.0    # N m
    lock_recovery: hold        # command at the limit outside rho: hold until calm, re-enter
    performance:
      kind: eftpf
      initial_bound: 1.0
      final_bound: 0.02
      settling_time: 0.5
      alpha: 2.0
    differentiator:
      kind: istd
      speed: 150.0             # R; paper: 50
      a1: 5.0
      b1: 5.0
      c1_numerator: 5
      c1_denominator: 3
      a2: 5.0
      b2: 5.0
      c2_numerator: 5
      c2_denominator: 3
      substeps: 2              # R h = 0.075 per RK4 sub-step at 1 kHz, 0.3 at 250 Hz
      initialization: difference

trajectory:
  ros__parameters:
    kind: sine
    amplitude: 1.0
    frequency: 2.0             # y_d = sin 2t
    phase: 0.0
    offset: 0.0
