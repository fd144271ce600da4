# Override: the paper's 0.5 rad step (Figs. 11-14). Use after default.yaml or paper.yaml.
trajectory:
  ros__parameters:
    kind: step
    initial: 0.0
    goal: 0.5
    step_time: 0.0
