"""The networks: the autoencoder architectures (`models`), the CPU convolution forms (`conv`,
`winograd`) and the ELBO's terms (`losses`)."""
