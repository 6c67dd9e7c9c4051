"""Suite-wide hooks. ``make test`` runs the suite on two pytest-xdist workers with ``--dist loadgroup``: each test
directory is one group, so a directory's session- and module-scoped fixtures (a generated world, an exported root,
an experiment's runs) are built once, on one worker, instead of once per worker."""

from __future__ import annotations

from pathlib import Path

import pytest


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        item.add_marker(pytest.mark.xdist_group(Path(item.path).parent.name))
