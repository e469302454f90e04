"""A planted package for tests/test_layout_rules.py: b breaks each rule against a."""
