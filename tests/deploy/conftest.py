"""The deployment files of the repository, for the deployment tests."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest


@dataclass(frozen=True)
class Deploy:
    root: Path

    @property
    def compose(self) -> Path:
        return self.root / "docker-compose.yml"

    @property
    def dockerfile(self) -> Path:
        return self.root / "deploy" / "Dockerfile"

    @property
    def dockerignore(self) -> Path:
        return self.root / ".dockerignore"

    @property
    def generator(self) -> Path:
        return self.root / "deploy" / "make_compose.py"

    @property
    def probe(self) -> Path:
        return self.root / "deploy" / "healthcheck.py"


@pytest.fixture(scope="session")
def d(repo: Path) -> Deploy:
    """The repository's compose file, Dockerfile, .dockerignore, generator and probe."""
    return Deploy(repo)
