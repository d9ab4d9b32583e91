"""The EMS contract every node and runner shares (docs/design.md): one owner per rule."""
