"""The recorder process and the recording format (SQLite, WAL)."""
