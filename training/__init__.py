"""Training: the batched formation environment, MAPPO trainer, baselines, distillation, experiments."""
