"""Tests of app/core: the navigation method."""
