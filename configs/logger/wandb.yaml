# Weights & Biases, besides the CSV log (<run_dir>/csv/metrics.csv) that every run writes. Any WandbLogger
# argument can be set (logger.entity=team, logger.tags=[a,b], logger.group=ablation) or added (+logger.KEY=...).
# mode: auto = online when an account is configured (WANDB_API_KEY or a wandb login), offline otherwise (nothing
# blocks on the network; upload later with `wandb sync <run_dir>/wandb/offline-*`); disabled: CSV only.
_target_: lightning.pytorch.loggers.WandbLogger
project: lfplatform
entity: null
group: ${oc.select:run_group,null}   # `lfplatform ablate`: <study>/<row>
tags: ${oc.select:run_tags,[]}     # `lfplatform ablate`: study:, row:, seed:, stage:
notes: null
name: ${oc.select:run_title,null}  # null: a -m sweep job's overrides, else the run directory's name
mode: auto             # auto | online | offline | disabled
log_model: false
