"""The package version: the Rust workspace's (Cargo.toml ``[workspace.package] version``)."""

__version__ = "0.1.0"
