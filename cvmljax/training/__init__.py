"""Training the autoencoder: the jitted step and its loop (`train`), orbax checkpoints
(`checkpoint`), the learning-rate schedules (`schedules`) and the reference's plateau rule
(`plateau`), encoding crops to latents (`encode`, `augmented_latents`)."""
