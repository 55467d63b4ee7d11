"""Training: the shared harness (:mod:`workbench.train.harness`) and one module per recipe
(:mod:`workbench.train.encoder` for the scene encoder)."""
