"""Tests of app/db: the SQL layer."""
