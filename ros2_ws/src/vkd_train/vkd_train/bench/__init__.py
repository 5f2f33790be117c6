"""``vkd bench`` targets, one module each; every one prints ratios measured side by side in one run."""
