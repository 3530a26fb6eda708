"""Training the autoencoder: the jitted step and its loop (`train`), orbax checkpoints
(`checkpoint`), the learning-rate plateau rule (`plateau`), encoding crops to latents (`encode`,
`augmented_latents`)."""
