"""Example lfplatform plugin: a fusion module registered through entry points."""
