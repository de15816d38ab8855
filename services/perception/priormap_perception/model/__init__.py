"""The perception model (configs, modules, losses, decoding)."""
