"""SQLite persistence (sqlite-utils), with migrations."""

from .migrations import MIGRATIONS, applied, migrate
from .store import BadDatabase, Store, StoreError, Writer, connect, refuse_foreign

__all__ = ["MIGRATIONS", "BadDatabase", "Store", "StoreError", "Writer", "applied", "connect", "migrate",
           "refuse_foreign"]
