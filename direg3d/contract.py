"""The exported model's contract: what the exporter writes and the runtime checks (torch-free).

One place for the format version, the input and output names, their dtypes and shapes, the
crop size, the metadata and stereo layouts, the batch limits, the keypoint order, the hand
template and its mean size. ``direg3d-export`` stores a :class:`ModelContract` as JSON in the
ONNX file's metadata (key ``contract``); ``runtime.ModelSession`` reads it back, checks it
against the graph's own inputs and outputs, and the runtime sizes its buffers from it.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

from direg3d.handmodel.skeleton import Keypoint

FORMAT_VERSION = "direg3d-onnx-2"
CROP_SIZE = 128  # crops are CROP_SIZE x CROP_SIZE, one channel, uint8
METADATA_DIM = 28  # DESIGN.md's metadata vector, raw (the graph normalises it)
STEREO_DIM = 12  # R_ab row-major, t_ab metres, raw
MAX_CROPS = 4  # two hands x two cameras
MAX_PAIRS = 2
NUM_KEYPOINTS = 21
INPUTS = ("crops", "meta", "pairs", "stereo")
FIXED_INPUTS = ("crop_valid", "pair_valid")  # the static 4 / 2 variant's validity masks
#: per crop; the pair outputs are the same with a ``pair_`` prefix, then the 2D head's
OUTPUTS = ("keypoints", "logvar", "vertices", "rotation", "pose", "shape", "wrist")
OUTPUTS_2D = ("keypoints_2d", "keypoints_2d_spread")
_ORT_TYPES = {"uint8": "tensor(uint8)", "float32": "tensor(float)", "int64": "tensor(int64)"}


def _from_json(cls, text: str, what: str, tuples: tuple[str, ...]):
    """A contract dataclass from its JSON (lists back to the tuples ``tuples`` name); an
    unreadable one raises ``ValueError`` naming ``what``."""
    try:
        data = json.loads(text)
        for name in tuples:
            data[name] = tuple(data[name])
        return cls(**data)
    except (TypeError, ValueError, KeyError) as exc:
        raise ValueError(f"{what} is unreadable ({exc})") from None


def output_names(with_decoder: bool = False, keypoints_2d: bool = False) -> list[str]:
    """The graph's outputs in order: crop outputs, pair outputs, the 2D head's, the decoder's."""
    names = list(OUTPUTS) + [f"pair_{k}" for k in OUTPUTS]
    names += list(OUTPUTS_2D) if keypoints_2d else []
    return names + ["vertices_decoder"] if with_decoder else names


@dataclass(frozen=True)
class ModelContract:
    """What an exported direg3d model takes and gives.

    Outputs are in each crop's virtual camera frame (a pair's: its first view's), metres; the
    keypoints in ``keypoint_order``; ``mean_hand_size_m`` is the sum of the 20 bone lengths of
    the mean hand the network assumes for a hand seen by one camera.
    """

    hand_template_id: str
    mean_hand_size_m: float
    keypoints_2d: bool = False
    fixed: bool = False
    with_decoder: bool = False
    format_version: str = FORMAT_VERSION
    crop_size: int = CROP_SIZE
    metadata_dim: int = METADATA_DIM
    stereo_dim: int = STEREO_DIM
    max_crops: int = MAX_CROPS
    max_pairs: int = MAX_PAIRS
    keypoint_order: tuple[str, ...] = field(
        default_factory=lambda: tuple(k.name.lower() for k in Keypoint)
    )

    def inputs(self) -> dict[str, tuple[str, tuple]]:
        """Input name -> (dtype, shape); "N" and "P" are the dynamic crop and pair counts."""
        n, p = (self.max_crops, self.max_pairs) if self.fixed else ("N", "P")
        spec = {
            "crops": ("uint8", (n, 1, self.crop_size, self.crop_size)),
            "meta": ("float32", (n, self.metadata_dim)),
            "pairs": ("int64", (p, 2)),
            "stereo": ("float32", (p, self.stereo_dim)),
        }
        if self.fixed:
            spec["crop_valid"] = ("float32", (self.max_crops,))
            spec["pair_valid"] = ("float32", (self.max_pairs,))
        return spec

    def outputs(self) -> list[str]:
        return output_names(self.with_decoder, self.keypoints_2d)

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str, source: str = "model") -> ModelContract:
        return _from_json(cls, text, f"{source}: its contract", ("keypoint_order",))

    def check(self, source: str) -> None:
        """Refuse a contract this build cannot run (another format, layout or keypoint order)."""
        ours = ModelContract(self.hand_template_id, self.mean_hand_size_m)
        for name in (
            "format_version",
            "crop_size",
            "metadata_dim",
            "stereo_dim",
            "max_crops",
            "max_pairs",
            "keypoint_order",
        ):
            if getattr(self, name) != getattr(ours, name):
                raise ValueError(
                    f"{source}: contract {name} is {getattr(self, name)!r}, this direg3d expects "
                    f"{getattr(ours, name)!r}"
                )
        if not 0.3 < self.mean_hand_size_m < 2.0:
            raise ValueError(
                f"{source}: contract mean_hand_size_m {self.mean_hand_size_m!r} is not a hand's"
            )

    def check_session(self, session, source: str) -> None:
        """The ONNX graph's own inputs and outputs are the contract's, by name, dtype and
        static dimension; what differs is named."""
        got_in = {i.name: i for i in session.get_inputs()}
        want_in = self.inputs()
        if list(got_in) != list(want_in):
            raise ValueError(
                f"{source}: inputs {list(got_in)} differ from the contract's {list(want_in)}"
            )
        for name, (dtype, shape) in want_in.items():
            i = got_in[name]
            if i.type != _ORT_TYPES[dtype]:
                raise ValueError(f"{source}: input {name!r} is {i.type}, the contract says {dtype}")
            fixed = [(a, b) for a, b in zip(i.shape, shape, strict=False) if isinstance(b, int)]
            if len(i.shape) != len(shape) or any(a != b for a, b in fixed):
                raise ValueError(
                    f"{source}: input {name!r} has shape {i.shape}, the contract says {list(shape)}"
                )
        got_out = [o.name for o in session.get_outputs()]
        if got_out != self.outputs():
            raise ValueError(
                f"{source}: outputs {got_out} differ from the contract's {self.outputs()}"
            )


# --------------------------------------------------------------------------- the hand detector
DETECTOR_FORMAT_VERSION = "direg3d-detector-2"
#: what earlier detector formats' maps were (a file of one is refused, and says why)
RETIRED_DETECTOR_FORMATS = {"direg3d-detector-1": "one centre heatmap per side at stride 8"}


def detector_format_problem(made: str | None) -> str | None:
    """Why a detector file or checkpoint of format ``made`` cannot be used here (None: it can)."""
    if made == DETECTOR_FORMAT_VERSION:
        return None
    why = f"format_version {made!r}, expected {DETECTOR_FORMAT_VERSION!r}"
    if made in RETIRED_DETECTOR_FORMATS:
        why += (
            f"; {made} had {RETIRED_DETECTOR_FORMATS[made]}, which this direg3d no longer "
            "decodes: retrain it with direg3d-train-detector and export it"
        )
    return why


#: the detector canvas sides a network and its data may have: multiples of the network's
#: coarsest stride (32), small enough for a frame-rate pass (``DetectorContract.canvas_size``)
CANVAS_SIZES = range(96, 513, 32)


def check_canvas_size(size, name: str = "canvas_size") -> int:
    """``size`` if it is a detector canvas side of :data:`CANVAS_SIZES`, else ``ValueError``."""
    if isinstance(size, bool) or not isinstance(size, int) or size not in CANVAS_SIZES:
        raise ValueError(
            f"{name}: expected a multiple of 32 from {CANVAS_SIZES.start} to "
            f"{CANVAS_SIZES.stop - 1} pixels, got {size!r}"
        )
    return size


@dataclass(frozen=True)
class DetectorContract:
    """What an exported hand detector takes and gives (``detector/``).

    Input ``frames`` (N, 1, canvas, canvas) uint8: upright detector canvases
    (``detector/frames.py``), one per camera. Output ``maps`` (N, 5, canvas / stride, canvas /
    stride) float32: the logit of "a hand's centre is in this cell" (either side), the logit of
    "that hand is a left hand", the centre's offset x, y in cells, log(box side /
    size_unit_px); boxes are squares of ``box_padding`` x the hand's visible extent.

    ``canvas_size`` is the exported network's own (any of :data:`CANVAS_SIZES`: a larger canvas
    sees small hands at more pixels for more time); the rest is fixed.

    Format ``direg3d-detector-1`` (one centre heatmap per side at stride 8) is refused: its maps
    mean something else, and its network cannot be converted (retrain).
    """

    format_version: str = DETECTOR_FORMAT_VERSION
    canvas_size: int = 160
    stride: int = 4
    map_channels: int = 5
    size_unit_px: float = 16.0
    box_padding: float = 1.2
    sides: tuple[str, ...] = ("right", "left")
    max_batch: int = 2  # one canvas per camera (the graph itself takes any N)

    @property
    def grid(self) -> int:
        return self.canvas_size // self.stride

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str, source: str = "detector") -> DetectorContract:
        return _from_json(cls, text, f"{source}: its detector contract", ("sides",))

    def check_session(self, session, source: str) -> None:
        """Refuse a graph whose input or output differs from the contract (named)."""
        ours = DetectorContract(format_version=self.format_version, canvas_size=self.canvas_size)
        if self != ours or self.format_version != DETECTOR_FORMAT_VERSION:
            raise ValueError(f"{source}: detector contract {self} is not this direg3d's")
        check_canvas_size(self.canvas_size, f"{source}: its detector contract's canvas_size")
        ins, outs = session.get_inputs(), session.get_outputs()
        if [i.name for i in ins] != ["frames"] or ins[0].type != "tensor(uint8)":
            raise ValueError(
                f"{source}: inputs {[(i.name, i.type) for i in ins]}, the detector contract says "
                "[('frames', 'tensor(uint8)')]"
            )
        if list(ins[0].shape[1:]) != [1, self.canvas_size, self.canvas_size]:
            raise ValueError(
                f"{source}: input 'frames' has shape {ins[0].shape}, the contract says "
                f"[N, 1, {self.canvas_size}, {self.canvas_size}]"
            )
        if [o.name for o in outs] != ["maps"]:
            raise ValueError(
                f"{source}: outputs {[o.name for o in outs]}, the contract says ['maps']"
            )


# --------------------------------------------------------------------------- the hand verifier
VERIFIER_FORMAT_VERSION = "direg3d-verifier-1"


@dataclass(frozen=True)
class VerifierContract:
    """What an exported hand verifier takes and gives (``detector/verifier_network.py``).

    Input ``patches`` (N, 1, patch_size, patch_size) uint8: upright patches of ``context`` x a
    candidate box (``detector/patches.py``). Output ``verdict`` (N, 5) float32: the logit of
    "the box is on a hand" (IoU >= 0.5 with its box), the logit of "that hand is a left hand",
    the hand box's centre x, y from the patch centre in candidate box sides (the patch's
    upright frame), log(hand box side / candidate box side).
    """

    format_version: str = VERIFIER_FORMAT_VERSION
    patch_size: int = 64
    context: float = 1.6
    outputs: int = 5

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str, source: str = "verifier") -> VerifierContract:
        return _from_json(cls, text, f"{source}: its verifier contract", ())

    def check_session(self, session, source: str) -> None:
        """Refuse another format, or a graph whose input or output differs (named)."""
        if self != VerifierContract():
            raise ValueError(f"{source}: verifier contract {self} is not this direg3d's")
        ins, outs = session.get_inputs(), session.get_outputs()
        if [i.name for i in ins] != ["patches"] or ins[0].type != "tensor(uint8)":
            raise ValueError(
                f"{source}: inputs {[(i.name, i.type) for i in ins]}, the verifier contract says "
                "[('patches', 'tensor(uint8)')]"
            )
        if list(ins[0].shape[1:]) != [1, self.patch_size, self.patch_size]:
            raise ValueError(
                f"{source}: input 'patches' has shape {ins[0].shape}, the contract says "
                f"[N, 1, {self.patch_size}, {self.patch_size}]"
            )
        if [o.name for o in outs] != ["verdict"]:
            raise ValueError(
                f"{source}: outputs {[o.name for o in outs]}, the contract says ['verdict']"
            )
