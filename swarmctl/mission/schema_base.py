"""What every mission section shares: strict, frozen models and the common field types."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

Vec = Annotated[list[float], Field(min_length=2, max_length=3)]
NonNegFloat = Annotated[float, Field(ge=0)]


class Section(BaseModel):
    """Unknown keys are errors: a misspelt field must not silently take its default."""

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)


def read_secret(file: str | None, env: str | None, base: Path | None = None) -> str | None:
    """A password from an environment variable or a file's first line (relative to
    ``base``, the mission's folder), never from the mission itself; None when neither is
    given. ValueError names where it should have come from (never the secret)."""
    if env is not None:
        value = os.environ.get(env)
        if value is None:
            raise ValueError(f"environment variable {env} is not set")
        return value
    if file is not None:
        path = Path(file)
        if base is not None and not path.is_absolute():
            path = base / path
        try:
            return path.read_text().strip()
        except OSError as exc:
            raise ValueError(f"cannot read {path}: {exc.strerror}") from None
    return None
