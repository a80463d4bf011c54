"""Repositories: the SQL queries of each domain, taking an AsyncSession inside the caller's transaction."""
