# <output_dir>/logs/version_N/metrics.csv, a new N for every start: Lightning's CSV writer deletes an
# existing metrics.csv in its folder, so a resumed run must not share the folder of the run it resumes.
_target_: lightning.pytorch.loggers.CSVLogger
save_dir: ${paths.output_dir}
name: logs
version: null
