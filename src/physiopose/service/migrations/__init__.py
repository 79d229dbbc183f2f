"""Alembic migrations of the service database (run by :func:`physiopose.service.migrate.upgrade`)."""
