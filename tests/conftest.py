"""Stop at once when the tests would run some other checkout's code.

The code under test is the ``chronofleet`` package the interpreter imports (the checkout's root,
installed editable into ``.venv`` by ``make``).  A venv made for another checkout would test that
one instead, and every failure would be a puzzle; say so in one line instead.
"""

from pathlib import Path

import pytest

import chronofleet

CHECKOUT = Path(__file__).resolve().parent.parent


def pytest_configure(config: pytest.Config) -> None:
    installed = Path(chronofleet.__file__).resolve().parent
    if installed != CHECKOUT:
        raise pytest.UsageError(f"this interpreter's chronofleet is {installed}, not this checkout ({CHECKOUT}): "
                                "run `make test` here (it installs this checkout into its own .venv)")
