"""Training recipes: a frozen TrainConfig and run(cfg) per model."""
