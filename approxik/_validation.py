"""Checks at the public boundary: cast, check shape and finiteness, raise ``ValueError`` naming the problem."""
import numpy as np


class ProblemNotInstalled(ValueError):
    """A valid problem spec that this installation cannot run: a plug-in's distribution or a shipped robot's
    files are not installed here (or do not load).
    """


def check_vector(value, length, name):
    """Return ``value`` as a finite float64 vector of the given length.

    Raises
    ------
    ValueError
        If the shape is not ``(length,)`` or an entry is NaN or infinite.
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"Expected {name} as an array of {length} numbers, got {value!r}") from exc
    if arr.shape != (length,):
        raise ValueError(f"Expected {name} with shape ({length},), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"Expected finite values in {name}, got {arr}")
    return np.ascontiguousarray(arr)


def check_pose(pose, name="pose"):
    """Return a pose (x, y, z, qw, qx, qy, qz) with its quaternion normalised.

    Raises
    ------
    ValueError
        If the pose does not have 7 finite entries or its quaternion is (numerically) zero.
    """
    pose = check_vector(pose, 7, name).copy()
    norm = np.linalg.norm(pose[3:])
    if norm < 1e-12:
        raise ValueError(f"Expected a non-zero quaternion in {name}[3:] (qw, qx, qy, qz), got {pose[3:]}")
    pose[3:] /= norm
    return pose


def check_positive(value, name, allow_zero=False):
    """Return ``value`` as float, requiring it to be finite and positive (or non-negative)."""
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"Expected {name} as a number, got {value!r}") from exc
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        expected = "non-negative" if allow_zero else "positive"
        raise ValueError(f"Expected a finite {expected} {name}, got {value!r}")
    return v


def check_weights(weights, n_dims, n_features, name="weights", owner=""):
    """Return forcing-term weights as a finite float64 array of shape (n_dims, n_features).

    ``weights`` may be flat (dimension-major, ``n_dims * n_features`` values) or already of that shape.
    ``owner`` (e.g. ``"viapoint/joint"``) names what needs them in the error message.

    Raises
    ------
    ValueError
        If the values are not numbers, have another size or are NaN or infinite.
    """
    n = n_dims * n_features
    where = f" for {owner}" if owner else ""
    try:
        w = np.asarray(weights, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"Expected {n} {name} as numbers{where}, got {type(weights).__name__}") from exc
    if w.shape == (n,):
        w = w.reshape(n_dims, n_features)
    if w.shape != (n_dims, n_features):
        raise ValueError(f"Expected {name}{where} with {n} values (shape ({n},) or ({n_dims}, {n_features})), "
                         f"got shape {w.shape}")
    if not np.all(np.isfinite(w)):
        raise ValueError(f"Expected finite {name}{where}; {int(np.sum(~np.isfinite(w)))} are NaN or infinite")
    return np.ascontiguousarray(w)
