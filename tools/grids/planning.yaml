# Closed-loop planners × scenarios (no log: `evproc plan --scenario`), 5 seeds per task.
#   evproc sweep tools/grids/planning.yaml --out sweeps/planning
stage: plan
options:
  scenario: [head-on, two-balls, local-minimum, corridor]
  planner: [apf-rot, apf, roll]
  seeds: 5
  no-figures: true
