"""INSIGHT core library: token-uncertainty features, help-trigger models, checkpoints.

Nothing here touches the network. Importing this package is cheap: torch is imported only by
the modules that need it (models, checkpoint, scoring), so the numpy-only parts (contract,
features) work on a robot that has no torch installed.
"""

__version__ = "0.1.0"
