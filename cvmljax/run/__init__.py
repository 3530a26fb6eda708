"""A pose run on disk, stage by stage (`pipeline`: autoencoder -> latents -> heads -> poses),
its evaluation and reports (`evaluate`, `learning_curve`, `tsne`), the refinement over a split
(`refine_run`) and several autoencoders trained side by side (`ae_pool`)."""
