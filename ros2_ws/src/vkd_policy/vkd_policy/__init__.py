"""vkd_policy."""
