"""vkd_train."""
