"""ConLA: contrastive latent action learning from human videos, at cluster scale."""

__version__ = "0.1.0"
