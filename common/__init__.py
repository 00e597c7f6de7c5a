"""Shared pieces: shard format, tensor maps, aggregation, config, logging."""
