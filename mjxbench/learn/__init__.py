"""What the RL agents (mjxbench.agents) and the VLA heads (mjxbench.vla) share, one concept per module:
features (the RL observation vector), demos (demonstration rows), normalize (the one Normalizer),
splits (the one train/validation episode split), state (orbax training state), loop (the resumable
chunked training loop and its CLI interrupt handling), curves (training-curve plots)."""
