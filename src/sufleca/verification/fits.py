"""What verification receives from the pipeline: one correspondence fit per ranked pool view."""

from __future__ import annotations

import dataclasses

from ..types import Transform9D


@dataclasses.dataclass(frozen=True)
class FittedView:
    """The correspondence fit (docs/method.md steps 6-9) of one pool view: its index, the fit's
    status ("ok" or why it failed) and, when "ok", its ``T_cam_from_cad`` (camera from CAD frame,
    ``X_cam = R @ diag(s) @ X_cad + t``)."""

    view: int
    status: str
    T_cam_from_cad: Transform9D | None = None

    @property
    def ok(self) -> bool:
        return self.status == "ok" and self.T_cam_from_cad is not None
