# lfplatform fit +fusion=gated
name: gated
channels: 16
