"""A site: the folder a user writes about their building, and everything that reads it."""
