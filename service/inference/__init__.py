"""The inference core: detector, input policy, model metadata, backends, result documents."""
