"""``fml-server``: the coordinator of the networked F-ML-IRL federation (gRPC, clients dial in)."""
