"""Model builders: the scene encoder (:mod:`workbench.models.encoder`) and MoCo with labels
(:mod:`workbench.models.moco`)."""
