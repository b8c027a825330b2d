"""Issue 23, item 5: a checkpoint with any metadata field damaged is refused in one line naming it.

The shipped 3+ checkpoint is loaded, one field is rewritten (a wrong type, missing, NaN, huge,
empty), and the result is saved with torch.save and opened with Checkpoint: each must raise
CheckpointError with one line naming the file and the field, never another exception. The
fields are the ones the daemon acts on: format, version, the model's type and sizes, the image
and train settings, the calibration, the control rate and the normalisation.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest
import torch

from dtxd.dtxnet.checkpoint import ADDED, Checkpoint, CheckpointError
from dtxd.dtxnet.model import DTXNetConfig
from dtxd.dtxnet.train import TrainConfig
from dtxd.perception.image import ImageConfig
from tests.support.checkpoints import SHIPPED

pytestmark = pytest.mark.batch  # lockstep and computation only: no clock, no time bound

BIG = 10**400
MISSING = object()  # the field is deleted
# Values that are wrong for any field: each field adds those of its own kind.
COMMON = {"wrong type": ["bogus", {"a": 1}], "nan": [float("nan")], "huge": [1e300, -1e300, BIG, -BIG]}


@pytest.fixture(scope="module")
def shipped() -> dict:
    return torch.load(SHIPPED, map_location="cpu", weights_only=True)


def _cases() -> list[tuple[str, str, object, str]]:
    """(field path, kind, value, what the message must name); a path "a.b" is key b of mapping a."""
    cases = []

    def add(field: str, named: str, *, empty: list, missing: bool = True, extra: dict | None = None) -> None:
        kinds = {**COMMON, "empty": empty, **(extra or {})}
        if missing:
            kinds["missing"] = [MISSING]
        cases.extend((field, kind, v, named) for kind, values in kinds.items() for v in values)

    add("format", "format", empty=["", None])
    add("version", "version", empty=["", None], extra={"wrong type": ["1", True, 1.0, 2]})
    add("model_config", "model_config", empty=[{}, []])
    add("model_config.type", "model_config.type", empty=[""], extra={"wrong type": ["4+", 3, ["3+"]]})
    for f in dataclasses.fields(DTXNetConfig):
        if f.name != "type":
            add(f"model_config.{f.name}", f"model_config.{f.name}", empty=["", []], missing=False)
    add("model_config.bogus", "model_config.bogus", empty=[0], missing=False)
    for section, cls in (("image_config", ImageConfig), ("train_config", TrainConfig)):
        add(section, section, empty=[{}, []], missing=section == "train_config")
        added = ADDED.get(section.removesuffix("_config"), {})  # older checkpoints lack these: not damage
        for f in dataclasses.fields(cls):
            add(f"{section}.{f.name}", f"{section}.{f.name}", empty=["", []], missing=f.name not in added)
        add(f"{section}.bogus", f"{section}.bogus", empty=[0], missing=False)
    add("calibration", "calibration", empty=[{}, []])
    for key in ("v_thre", "v_ref"):
        add(f"calibration.{key}", f"calibration.{key}", empty=["", []], extra={"out of range": [0.0, -1.0, True]})
    add("calibration.bogus", "calibration.bogus", empty=[0], missing=False)
    add("control_rate", "control_rate", empty=["", []], missing=False, extra={"out of range": [1000, 0.1, True, 0]})
    add("normalisation", "normalisation", empty=[{}, []])
    for key in ("mean", "std"):
        add(f"normalisation.{key}", f"normalisation.{key}", empty=["", []], extra={"wrong type": [[1.0] * 5]})
    for key in ("mean", "std"):  # one item of the list
        add(f"normalisation.{key}.0", f"normalisation.{key}[0]", empty=[""], missing=False)
    add("normalisation.std.1", "normalisation.std[1]", empty=[], missing=False, extra={"out of range": [0.0, -1.0]})
    add("datasets", "datasets", empty=[""], missing=False, extra={"wrong type": [[{"path": "x"}], [{"steps": -1}]]})
    return cases


def _rewrite(data: dict, field: str, value: object) -> dict:
    """A copy of `data` with `field` (a.b.c: nested keys or list positions) set to `value`, or deleted."""
    head, _, rest = field.partition(".")
    out = dict(data) if isinstance(data, dict) else list(data)
    key = int(head) if isinstance(out, list) else head
    if rest:
        out[key] = _rewrite(out[key], rest, value)
    elif value is MISSING:
        del out[key]
    else:
        out[key] = value
    return out


CASES = _cases()


@pytest.mark.parametrize(
    ("field", "kind", "value", "named"), CASES, ids=[f"{f}-{k}-{str(v)[:12]}" for f, k, v, _ in CASES]
)
def test_a_damaged_field_is_refused_in_one_line_naming_it(
    tmp_path: Path, shipped: dict, field: str, kind: str, value: object, named: str
) -> None:
    path = tmp_path / "dtxnet-3+.pt"
    torch.save(_rewrite(shipped, field, value), path)
    with pytest.raises(CheckpointError) as err:
        Checkpoint(path)
    msg = str(err.value)
    assert "\n" not in msg and str(path) in msg, msg
    assert _names(msg, named, value is MISSING), msg


def _names(message: str, field: str, missing: bool) -> bool:
    """Whether the message names the field: a.b, or [a] and b (a dataclass's check), or "a lacks b"."""
    parent, _, key = field.rpartition(".")
    if field in message or (parent and f"[{parent}]" in message and re.search(rf"\b{key}\b", message)):
        return True
    return missing and re.search(rf"{parent or field} lacks ([a-z_]+, )*{key}\b", message) is not None


def test_a_checkpoint_holding_only_its_format_names_what_it_lacks(tmp_path: Path) -> None:
    path = tmp_path / "bare.pt"
    torch.save({"format": "dtxd-dtxnet"}, path)
    with pytest.raises(CheckpointError, match=r"lacks version, model_config, state_dict"):
        Checkpoint(path)


@pytest.mark.parametrize("rate", [1000, 0.1, True, 1e300])
def test_a_control_rate_that_cannot_run_is_refused_at_open(tmp_path: Path, shipped: dict, rate: object) -> None:
    path = tmp_path / "rate.pt"
    torch.save({**shipped, "control_rate": rate}, path)
    with pytest.raises(CheckpointError) as err:
        Checkpoint(path)
    assert str(path) in str(err.value) and "control_rate" in str(err.value) and "1-100 Hz" in str(err.value)


def test_what_old_checkpoints_leave_out_still_loads(tmp_path: Path, shipped: dict) -> None:
    """Saved before dtxd stored them: no control rate (the config's is used) and no image settings."""
    old = {k: v for k, v in shipped.items() if k not in ("control_rate", "image_config")}
    torch.save(old, tmp_path / "old.pt")
    ck = Checkpoint(tmp_path / "old.pt")
    assert ck.control_rate is None and ck.image_config == ImageConfig()
    for rate in (1, 100, 15.0):
        torch.save({**shipped, "control_rate": rate}, tmp_path / "ok.pt")
        assert Checkpoint(tmp_path / "ok.pt").control_rate == float(rate)
