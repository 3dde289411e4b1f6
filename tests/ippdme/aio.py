"""Running async tests: a fresh event loop per test and a guard against hangs."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from functools import wraps
from typing import Any


def run(fn: Callable[..., Awaitable[Any]]) -> Callable[..., Any]:
    """Run an async test on a fresh event loop with a 10 s guard against hangs."""
    @wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        async def main() -> Any:
            async with asyncio.timeout(10):
                return await fn(*args, **kwargs)
        return asyncio.run(main())
    return wrapper
