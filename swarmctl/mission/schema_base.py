"""What every mission section shares: strict, frozen models and the common field types."""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

Vec = Annotated[list[float], Field(min_length=2, max_length=3)]
NonNegFloat = Annotated[float, Field(ge=0)]


class Section(BaseModel):
    """Unknown keys are errors: a misspelt field must not silently take its default."""

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)
