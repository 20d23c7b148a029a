"""Unsupervised training: the trainer, distributed (DDP) runs, training-shape pools."""
