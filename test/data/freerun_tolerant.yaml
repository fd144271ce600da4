# A tuning for the free-running graph on a small machine (test_nodes_freerun.py), on top of
# config/default.yaml. Free-running, the loop delay is what the machine gives: four Python
# nodes at 1 kHz keep both cores of the test machine busy (about 1.9 cores), a joint state is
# 2-4 ms old when the controller uses it, and periods are irregular (1-3 ms). The default's
# gains hold the bound with at most 3 periods of delay (offline, fj_sim.offline with the
# measurement delayed) and lose it in the free-running graph here, during the start-up
# transient. With these (slower bound: T1 = 1 s, rho_inf = 0.1 rad; gentler gains), the
# offline loop holds the bound with 10 periods of delay, and at 500 Hz with 5, with a
# start-up torque peak of 0.27 kN m instead of 2.9 kN m.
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
