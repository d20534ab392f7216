# Only the CSV log (<run_dir>/csv/metrics.csv) that every run writes: no dashboard.
