"""What a stage logs: its metrics file (the one source of truth), its lines as types, the
scalars read from it, and the sinks fed from it (TensorBoard, W&B)."""
