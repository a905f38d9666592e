"""Coordinator: the asyncio shell around the planning core, and the command line."""
