# Weights & Biases. mode: auto = online when an account is configured (WANDB_API_KEY or a wandb login),
# offline otherwise (nothing blocks on the network; upload later with `wandb sync <run_dir>/wandb/offline-*`).
name: wandb
project: lfplatform
mode: auto             # auto | online | offline | disabled
