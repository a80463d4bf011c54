"""Tests of app/adapters: the embedder, the vector indexes, the LLM client and the Redis adapters."""
