# Detection comparison (the detection issue): compensation method × threshold × scenario, on an
# evaluation seed (100) distinct from the seeds the detection defaults were tuned on (thresholds: 0;
# smoothing and min area: 7-13).
#   evproc sweep tools/grids/detection.yaml --out sweeps/detection --log-cache sweeps/logs
stage: detect
simulate:
  scenarios: [ball, aggressive-ball, static]
  seeds: [100]
  duration_s: 4.0
options:
  method: [none, linear, nonlinear]
  threshold: [adaptive, fixed, falanga]
summary: [event.precision, event.recall, event.f1, object.precision, object.recall, object.false_per_s,
          first_detection_range_m, position_error_m.median]
