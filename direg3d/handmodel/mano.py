"""A safe reader of the official MANO model files (``MANO_RIGHT.pkl``, ``MANO_LEFT.pkl``).

The files are Python-2 pickles holding chumpy arrays and a scipy sparse matrix. A pickle is
code, so it is never ``pickle.load``-ed plainly: :class:`_RestrictedUnpickler` resolves only
the globals on a short allow-list and maps chumpy's ``Ch`` and scipy's sparse matrices onto
inert stand-ins that just keep their state, so neither chumpy nor scipy needs to be installed.

MANO's joints are reordered into direg3d's keypoints with the fingertip vertices 745 (thumb),
317 (index), 444 (middle), 556 (ring), 673 (little), as in the MANO/OpenPose convention.
``MANO_LEFT.pkl`` ships with the x component of its first shape blend shapes' sign flipped
(the smplx project's known fix); it is detected from the data and corrected.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

MANO_TIP_VERTICES = np.array([745, 317, 444, 556, 673])
REQUIRED_KEYS = (
    "v_template",
    "shapedirs",
    "posedirs",
    "J_regressor",
    "weights",
    "kintree_table",
    "f",
    "hands_components",
    "hands_mean",
)


class _Stub:
    """Inert stand-in for a pickled object: keeps whatever state the pickle gives it."""

    def __init__(self, *args, **kwargs) -> None:
        self.args = args
        self.state: dict = {}

    def __setstate__(self, state) -> None:
        if isinstance(state, tuple) and len(state) == 2 and isinstance(state[1], dict):
            state = {**(state[0] or {}), **state[1]}
        self.state = state if isinstance(state, dict) else {"state": state}


class _ChumpyStub(_Stub):
    """chumpy.ch.Ch: the array is in the state's ``x``."""

    def to_array(self) -> np.ndarray:
        return np.asarray(self.state["x"])


class _SparseStub(_Stub):
    """scipy.sparse csc/csr matrix: rebuilt densely from data, indices, indptr, shape."""

    def to_array(self) -> np.ndarray:
        st = self.state
        shape = tuple(st.get("_shape") or st.get("shape"))
        data, indices, indptr = (np.asarray(st[k]) for k in ("data", "indices", "indptr"))
        out = np.zeros(shape)
        compressed_cols = self.kind == "csc"
        for major in range(len(indptr) - 1):
            sl = slice(indptr[major], indptr[major + 1])
            if compressed_cols:
                out[indices[sl], major] = data[sl]
            else:
                out[major, indices[sl]] = data[sl]
        return out


class _CscStub(_SparseStub):
    kind = "csc"


class _CsrStub(_SparseStub):
    kind = "csr"


#: (module, name) -> the object the unpickler may use. Everything else is refused.
_ALLOWED: dict[tuple[str, str], object] = {
    ("numpy.core.multiarray", "_reconstruct"): np._core.multiarray._reconstruct,
    ("numpy._core.multiarray", "_reconstruct"): np._core.multiarray._reconstruct,
    ("numpy.core.multiarray", "scalar"): np._core.multiarray.scalar,
    ("numpy._core.multiarray", "scalar"): np._core.multiarray.scalar,
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("copy_reg", "_reconstructor"): None,  # resolved below
    ("copyreg", "_reconstructor"): None,
    ("__builtin__", "object"): object,
    ("builtins", "object"): object,
    ("_codecs", "encode"): None,
    ("chumpy.ch", "Ch"): _ChumpyStub,
    ("chumpy.reordering", "Select"): _ChumpyStub,
    ("scipy.sparse.csc", "csc_matrix"): _CscStub,
    ("scipy.sparse._csc", "csc_matrix"): _CscStub,
    ("scipy.sparse.csr", "csr_matrix"): _CsrStub,
    ("scipy.sparse._csr", "csr_matrix"): _CsrStub,
}


def _reconstructor(cls, base, state):
    """copyreg._reconstructor restricted to the allowed stand-in classes and object."""
    if not (isinstance(cls, type) and issubclass(cls, _Stub)):
        raise pickle.UnpicklingError(f"refused to reconstruct {cls!r}")
    if base is object:
        return object.__new__(cls)
    raise pickle.UnpicklingError(f"refused base {base!r} for {cls!r}")


def _codecs_encode(text, encoding="utf-8"):
    """_codecs.encode as Python 3 protocol-2 pickles use it for bytes (latin1 strings only)."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise pickle.UnpicklingError(f"refused _codecs.encode({type(text).__name__}, {encoding!r})")
    return text.encode("latin1")


_ALLOWED[("copy_reg", "_reconstructor")] = _reconstructor
_ALLOWED[("copyreg", "_reconstructor")] = _reconstructor
_ALLOWED[("_codecs", "encode")] = _codecs_encode


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, source: str) -> None:
        super().__init__(file, encoding="latin1", fix_imports=True)
        self.source = source

    def find_class(self, module: str, name: str):
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise pickle.UnpicklingError(
                f"{self.source}: refused to load global {module}.{name}: a MANO file holds only "
                "numpy arrays, chumpy arrays and a scipy sparse matrix (allowed: "
                + ", ".join(sorted({f"{m}.{n}" for m, n in _ALLOWED}))
                + ")"
            ) from None


def _to_array(value) -> np.ndarray:
    if isinstance(value, (_ChumpyStub, _SparseStub)):
        return np.asarray(value.to_array(), dtype=np.float64)
    return np.asarray(value)


def read_mano_pickle(path: str | Path) -> dict[str, np.ndarray]:
    """The raw arrays of a MANO pickle (keys as in the file), read safely."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such MANO file")
    with path.open("rb") as fh:
        try:
            data = _RestrictedUnpickler(fh, str(path)).load()
        except pickle.UnpicklingError:
            raise
        except Exception as exc:  # a truncated or garbled file
            raise ValueError(f"{path}: not a readable MANO pickle: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a dict of arrays, got {type(data).__name__}")
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise ValueError(f"{path}: missing keys {missing}")
    return {k: _to_array(data[k]) for k in REQUIRED_KEYS}


def load_mano(path: str | Path, side: str = "right") -> dict[str, np.ndarray]:
    """MANO arrays in ``HandModel``'s layout (see :mod:`direg3d.handmodel.model`)."""
    if side not in ("right", "left"):
        raise ValueError(f"side: expected 'right' or 'left', got {side!r}")
    raw = read_mano_pickle(path)
    v = raw["v_template"]
    n_v = v.shape[0]
    shapedirs = raw["shapedirs"].reshape(n_v, 3, -1)
    if side == "left":
        shapedirs = _fix_left_shapedirs(v, shapedirs)
    kintree = raw["kintree_table"].astype(np.int64)
    expected_parents = np.array([-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14])
    parents = kintree[0].copy()
    parents[0] = -1
    if parents.shape != (16,) or not np.array_equal(parents, expected_parents):
        raise ValueError(
            f"{path}: key 'kintree_table': expected MANO's 16-joint tree, got {kintree[0]}"
        )
    if n_v <= MANO_TIP_VERTICES.max():
        raise ValueError(f"{path}: key 'v_template': {n_v} vertices, too few for MANO's fingertips")
    return {
        "v_template": v,
        "faces": raw["f"].astype(np.int64),
        "weights": raw["weights"],
        "j_regressor": raw["J_regressor"],
        "shapedirs": shapedirs,
        "posedirs": raw["posedirs"].reshape(n_v, 3, -1),
        "tip_vertices": MANO_TIP_VERTICES.copy(),
        "hands_components": raw["hands_components"],
        "hands_mean": raw["hands_mean"].reshape(45),
    }


def _fix_left_shapedirs(v_template: np.ndarray, shapedirs: np.ndarray) -> np.ndarray:
    """Flip the x component of MANO_LEFT's shape blend shapes where the file has it wrong.

    The first shape component mostly scales the hand about its centre, so each of its x, y and z
    components correlates positively with the template's centred coordinates. In the shipped
    MANO_LEFT.pkl the x component correlates negatively (it was copied from the right hand):
    then the x components of all blend shapes are negated.
    """
    centred = v_template - v_template.mean(0)
    corr = np.sum(shapedirs[:, :, 0] * centred, axis=0)
    if corr[0] < 0 and corr[1] > 0 and corr[2] > 0:
        shapedirs = shapedirs.copy()
        shapedirs[:, 0, :] *= -1.0
    return shapedirs
