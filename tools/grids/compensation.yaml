# η × γ of the nonlinear warp on the simulator's motion sequences (static scene only), seed 0.
#   evproc sweep tools/grids/compensation.yaml --out sweeps/compensation
stage: compensate
simulate:
  scenarios: [sequences]
  seeds: [0]
options:
  methods: linear,nonlinear
  static-only: true
config:
  compensation.eta: [1.0, 1.05, 1.1]
  compensation.gamma: [0.0, 0.2]
