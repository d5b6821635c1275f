"""What a stage logs: its metrics file (the one source of truth), the scalars read from
it, and the sinks fed from it (TensorBoard, W&B)."""
