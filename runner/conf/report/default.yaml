# A comparison report written when a sweep ends (the reports layer, docs/cli.md).
defaults:
  - report_schema
  - _self_
enabled: false
output: null     # path of the HTML file; null = report.html in the sweep's output directory
options: {}      # reports.ReportOptions, e.g. {sweep_threshold: 50, roa_axes: [ic_x, ic_theta]}
