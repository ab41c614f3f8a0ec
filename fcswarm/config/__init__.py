"""The scenario: its schema, TOML reading and writing, validation, generated swarms and the
[hardware] section. Pure data and checks, no I/O but reading files.
"""
