"""Training: the DeepSpeed config builder, the Ray Train worker loops, checkpoints and exports."""
