"""``fml-client``: one federation client, wrapping a learner on one private shard."""
