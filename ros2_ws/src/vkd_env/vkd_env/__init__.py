"""vkd_env."""
