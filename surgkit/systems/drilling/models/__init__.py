"""Seed 003's learned controllers: HECO (:mod:`.heco`) and the VAE baseline (:mod:`.vae`)."""
