"""Latent-space pieces of Luck et al. (2019): time-contrastive autoencoder, latent dynamics,
trajectory-optimisation exploration (Alg. 1)."""
