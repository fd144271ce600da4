# A tuning for the free-running graph (fj-run without --lockstep, fj-bench graph/soak, the
# free-running tests), on top of config/default.yaml:  fj-run config/default.yaml
# config/freerun.yaml.  Free-running, the loop delay and its jitter are what the machine
# gives: on this project's 2-core machine a joint state is answered 0.6-2 ms after its
# stamp, periods vary 0.4-2 ms, and a node stalls for 10-30 ms now and then (the plant then
# catches up with the command held). The default's start-up transient (2.8 kN m peak,
# saturating at torque_limit with that jitter) loses the bound there in most runs. With
# these (slower bound: T1 = 1 s, rho_inf = 0.1 rad; gentler gains, R = 150), the offline
# loop holds the bound with 10 periods of delay, and at 500 Hz with 5, with a start-up
# torque peak of 0.27 kN m.
controller:
  ros__parameters:
    k1: 3.0
    k2: 8.0
    k3: 5.0
    k4: 3.0
    performance:
      final_bound: 0.1
      settling_time: 1.0
    differentiator:
      speed: 150.0
