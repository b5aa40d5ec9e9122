# wirebonder_ff default configuration: one ros__parameters block per node.
# Units: SI (m, s, A, N, kg). Doubles carry a decimal point (ROS refuses an int
# for a double parameter).
#
# The simulated x-stage: 0.9 kg moving mass, 15 N/A motor with magnetic
# saturation at i_max = 10 A, 2 kHz servo, 20 nm encoder noise, 5 nm resolution.
# The training task peaks at about 5.2 A of NOILC current, so the optimal phi is
# about 1.9 x the peak NOILC current, as in the paper.

plant_simulator:
  ros__parameters:
    mass: 0.9                    # kg (truth)
    motor_constant: 15.0         # N/A
    damping: 3.0                 # N s/m
    i_max: 10.0                  # A, current saturation (paper eq. 13)
    noise_std: 2.0e-8            # m, white encoder noise
    encoder_resolution: 5.0e-9   # m
    flex_frequency_hz: 0.0       # Hz, 0 = rigid body only
    flex_damping: 0.05
    servo_rate_hz: 2000.0        # Hz
    mode: lockstep               # lockstep | realtime
    servo.delay_samples: 2       # loop delay y_k -> its command applied (realtime: >= 1)
    seed: 1
    publish_clock: true
    diagnostics_period: 1.0      # s
    realtime_priority: 50        # realtime: SCHED_FIFO priority (0 = normal scheduler)
    command_timeout: 0.01        # s, realtime: no answer this long -> amplifier off
    brake_damping: 150.0         # N s/m, dynamic brake while the amplifier is off

controller:
  ros__parameters:
    servo_rate_hz: 2000.0        # Hz, must equal the plant's
    mode: lockstep               # lockstep | realtime, must equal the plant's
    servo.delay_samples: 2       # samples, must equal the plant's
    servo.continuation_samples: 24  # commands sent ahead for late ones (realtime)
    feedback.kp: 2842.446        # A/m   (60 Hz bandwidth, lead ratio 3)
    feedback.ki: 107157.69       # A/(m s)
    feedback.kd: 20.10619        # A s/m
    feedback.tau: 8.841941e-4    # s, derivative filter
    u_max: 12.0                  # A, actuator limit
    error_limit: 2.0e-3          # m, |e| beyond this aborts the trial
    task.distances: [0.01, 0.01, 0.01, 0.01, 0.01]          # m, out and back
    task.accelerations: [20.0, 35.0, 50.0, 65.0, 80.0]      # m/s^2 peak
    task.dwell: 0.02             # s after every segment
    task.lead: 0.01              # s before the first move
    task.settle: 0.1             # s after the last move (the loop settles; NOILC keeps f = 0)
    feedforward.mode: none       # none | linear | wiener | ilc
    feedforward.theta: [0.0, 0.0]  # [theta1 A s/m, theta2 A s^2/m]
    feedforward.phi: 10.0        # A
    monitoring.publish: true     # per-sample reference / tracking_error / feedforward
    diagnostics_period: 1.0      # s
    realtime_priority: 50        # realtime: SCHED_FIFO priority (0 = normal scheduler)
    homing.threshold: 2.0e-4     # m, a trial starting farther from the stage homes first
    homing.acceleration: 5.0     # m/s^2, peak acceleration of the homing move
    homing.settle: 0.05          # s, rest after homing before the trial is recorded

ilc_learner:
  ros__parameters:
    model.mass: 0.93             # kg, nominal model (3 % off the truth)
    model.motor_constant: 14.6   # N/A
    model.damping: 2.5           # N s/m
    model.delay_samples: 0       # samples, nominal input delay (set by identify)
    model.current_loop_hz: 0.0   # Hz, nominal current-loop bandwidth, 0 = ideal (set by identify)
    ilc.initial: nominal         # nominal (F(theta_nom) r) | zero (feedback only)
    ilc.robust_filter: true      # robustness filter Q from the identified FRF
    ilc.friction_model: true     # NOILC through the Coulomb friction found in trial 1
    ilc.noise_gain: true         # lower the learning gain near the trial-to-trial noise
    ilc.saturation_model: true   # NOILC through the saturation's slope fitted to each trial
    ilc.robust_margin: 0.1
    ilc.trials: 15
    ilc.wf_relative: 1.0e-6      # wf = wf_relative * we * max|SP_hat|^2
    ilc.we: 1.0
    ilc_bf.trials: 6
    ilc_bf.mode: wiener          # wiener (phi fixed at the fit) | linear
    ilc_bf.w_relative: 1.0e-8
    fit.grid_points: 24
    trial_timeout: 60.0          # s, per trial
    identify.velocity: 0.015     # m/s, out-and-back move of the excitation
    identify.peak_fraction: 0.1  # multisine peak / min(identify.i_max, u_max)
    identify.i_max: 10.0         # A, rough saturation current

reproduce:
  ros__parameters:
    # Task flexibility: single out-and-back moves, ILC-BF relearns theta per
    # reference (paper Fig. 7): varying distance at 50 m/s^2, then varying peak
    # acceleration at 10 mm.
    flexibility.distances: [0.004, 0.007, 0.01, 0.014, 0.02, 0.01, 0.01, 0.01, 0.01, 0.01]
    flexibility.accelerations: [50.0, 50.0, 50.0, 50.0, 50.0, 20.0, 35.0, 50.0, 65.0, 80.0]
    # Extrapolation: references not used for fitting, run once with the fitted
    # linear and Wiener feedforward.
    extrapolation.distances: [0.006, 0.012, 0.016, 0.008]
    extrapolation.accelerations: [30.0, 45.0, 70.0, 75.0]
    landscape.points: 41
    identify: true               # identify the nominal model first (excitation trials)
