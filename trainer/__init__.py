"""trainer: DeepVIO networks trained from labelgen shards."""

__version__ = "0.1.0"
