"""The feed-forward Motion 3-to-4 network (issue "The feed-forward Motion 3-to-4 network"): not built yet."""
