"""Tests of app/sim: the text worlds, the in-process runner and the data folder."""
