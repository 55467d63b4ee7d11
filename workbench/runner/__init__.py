"""The closed-loop runner: ``workbench drive --bundle BUNDLE ...`` (see :mod:`workbench.runner.loop`)."""
