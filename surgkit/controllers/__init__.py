"""Rule-based and learned controllers, all implementing surgkit.policy.Policy."""
