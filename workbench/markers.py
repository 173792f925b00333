"""ArUco markers: the registry in ``markers/markers.toml``, placement on objects, images.

A *marker definition* (:class:`MarkerDefinition`) is what the registry file holds: the ArUco
dictionary (an OpenCV name such as ``"DICT_4X4_50"``), the marker id, its size (the side of
the black square [m]), the white quiet zone printed around it, and a *placement* rule. Placing
a definition on an object surface gives a :class:`workbench.episode.MarkerSpec` with
``T_object_marker`` (marker frame in the object frame, OpenCV ArUco axes: x right, y up, z out
of the marker face, origin at the square's centre).

Placement rules (a table under ``placement``), resolved against the object surface:

- ``T_object_marker = [[...], ...]``: an explicit 4x4 (row-major, metres);
- otherwise ``direction = [dx, dy, dz]`` (object frame; or ``face = "+x" | "-x" | ... | "-z"``):
  the marker is a flat label tangent to the surface at the surface point closest to a far point
  along that direction from the object centre (a box face centre, a point on a cylinder's side
  or cap), lifted ``gap`` metres along the outward normal (default 0.3 mm, so the rendered label
  sits just above the face). ``up`` (default object +z, or +y when the normal is along z) is
  projected onto the label plane to give the marker's y axis; ``rotation_deg`` turns the label
  in its plane; ``offset = [u, v]`` [m] slides it along its own x/y.

Scenes and sessions refer to a marker with a ``[marker]`` table, read by
:func:`marker_from_table`: either inline (``dictionary``, ``id``, ``size`` and
``T_object_marker`` or placement keys) or by reference (``file`` = a registry path relative to
the scene file, ``name`` = the entry), where inline keys override the registry entry.

cv2 is imported inside the functions that need it (images only), so this module is cheap to
import.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from .episode import MarkerSpec
from .errors import SceneError, VisionError
from .geometry import axis_angle_to_R, make_T

if TYPE_CHECKING:
    from .tactile.surfaces import Surface

Array = NDArray[np.float64]

__all__ = [
    "DEFAULT_GAP",
    "MarkerDefinition",
    "APRILTAG_DICTIONARIES",
    "aruco_dictionary",
    "check_on_surface",
    "dictionary_bits",
    "is_apriltag",
    "load_markers",
    "marker_corners_marker",
    "marker_from_table",
    "marker_image",
    "place_marker",
    "placement_T_object_marker",
]

DEFAULT_GAP = 3e-4  # [m] label lifted above the face it is stuck on
FACE_DIRECTIONS = {
    "+x": (1.0, 0.0, 0.0),
    "-x": (-1.0, 0.0, 0.0),
    "+y": (0.0, 1.0, 0.0),
    "-y": (0.0, -1.0, 0.0),
    "+z": (0.0, 0.0, 1.0),
    "-z": (0.0, 0.0, -1.0),
}
_PLACEMENT_KEYS = {"T_object_marker", "direction", "face", "up", "gap", "rotation_deg", "offset"}
_DEFINITION_KEYS = {"dictionary", "id", "size", "margin_modules", "placement", "description"}


@dataclass(frozen=True)
class MarkerDefinition:
    """One registry entry: an ArUco marker and where it goes on an object.

    ``size``: side of the black square [m]. ``margin_modules``: width of the white quiet zone
    around it, in marker modules (one module = size / (bits + 2)); the detector needs at least
    one. ``placement``: the rule described in the module docstring.
    """

    name: str
    dictionary: str
    id: int
    size: float
    margin_modules: float = 1.0
    placement: Mapping[str, Any] = field(default_factory=dict)
    description: str = ""
    source: str = ""

    def __post_init__(self) -> None:
        where = f"{self.source or 'marker'} [{self.name}]"
        if not isinstance(self.dictionary, str) or not self.dictionary.startswith("DICT_"):
            raise SceneError(
                f"{where}: dictionary: expected an OpenCV ArUco name like 'DICT_4X4_50', "
                f"got {self.dictionary!r}"
            )
        if isinstance(self.id, bool) or not isinstance(self.id, int) or self.id < 0:
            raise SceneError(f"{where}: id: expected an integer >= 0, got {self.id!r}")
        if not isinstance(self.size, int | float) or not (np.isfinite(self.size) and self.size > 0):
            raise SceneError(f"{where}: size: expected a positive length [m], got {self.size!r}")
        if self.size > 1.0:
            raise SceneError(
                f"{where}: size: expected metres (a marker of at most 1 m), got {self.size!r}"
            )
        if not (isinstance(self.margin_modules, int | float) and self.margin_modules >= 1):
            raise SceneError(
                f"{where}: margin_modules: expected a number >= 1 (the detector needs a white "
                f"quiet zone), got {self.margin_modules!r}"
            )
        unknown = set(self.placement) - _PLACEMENT_KEYS
        if unknown:
            raise SceneError(
                f"{where}: placement: unknown keys {sorted(unknown)}, "
                f"expected some of {sorted(_PLACEMENT_KEYS)}"
            )

    @property
    def bits(self) -> int:
        """Marker bits per side (4 for DICT_4X4_*); raises VisionError for an unknown name."""
        return dictionary_bits(self.dictionary)

    @property
    def module(self) -> float:
        """Side of one marker module (bit cell) [m]."""
        return self.size / (self.bits + 2)

    @property
    def label_size(self) -> float:
        """Side of the whole label, black square plus quiet zone [m]."""
        return self.size + 2 * self.margin_modules * self.module


# --------------------------------------------------------------------------- dictionaries


def aruco_dictionary(name: str) -> Any:
    """The ``cv2.aruco.Dictionary`` called ``name`` (e.g. ``"DICT_4X4_50"``).

    Raises VisionError naming the known dictionaries when the name is not one of them.
    """
    import cv2

    code = getattr(cv2.aruco, name, None) if isinstance(name, str) else None
    if not isinstance(name, str) or not name.startswith("DICT_") or not isinstance(code, int):
        known = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
        raise VisionError(f"unknown ArUco dictionary {name!r}; expected one of {known}")
    return cv2.aruco.getPredefinedDictionary(code)


#: OpenCV's AprilTag families (``cv2.aruco.DICT_APRILTAG_*``): first-class dictionaries, used
#: everywhere an ArUco name is (registry, ``[marker]``, ``[[markers]]``, sessions). OpenCV
#: draws and detects them with the ArUco pipeline; ``size`` is still the side of the black
#: square (the tag's outer black border), and a white quiet zone of ``margin_modules`` is
#: printed around it (AprilTag's own white border: one module).
APRILTAG_DICTIONARIES = (
    "DICT_APRILTAG_16h5",
    "DICT_APRILTAG_25h9",
    "DICT_APRILTAG_36h10",
    "DICT_APRILTAG_36h11",
)


def is_apriltag(name: str) -> bool:
    """Whether ``name`` is one of OpenCV's AprilTag families."""
    return name in APRILTAG_DICTIONARIES


def dictionary_bits(name: str) -> int:
    """Bits per marker side of dictionary ``name`` (4 for DICT_4X4_50, 6 for DICT_6X6_250)."""
    return int(aruco_dictionary(name).markerSize)


def _check_id(dictionary: str, marker_id: int, where: str) -> None:
    d = aruco_dictionary(dictionary)
    n = int(d.bytesList.shape[0])
    if not 0 <= marker_id < n:
        raise SceneError(f"{where}: id: {dictionary} holds ids 0..{n - 1}, got {marker_id}")


def marker_image(
    dictionary: str, marker_id: int, *, module_px: int = 32, margin_modules: float = 1.0
) -> NDArray[np.uint8]:
    """The marker as a grayscale image (uint8, 0 black / 255 white) with its quiet zone.

    Side = ``module_px * (bits + 2 + 2 * margin_modules)`` pixels; the black square is
    ``module_px * (bits + 2)`` pixels, centred. Row 0 is the marker's top (+y in marker axes).
    """
    import cv2

    d = aruco_dictionary(dictionary)
    bits = int(d.markerSize)
    if module_px < 1:
        raise ValueError(f"module_px must be >= 1, got {module_px}")
    inner = module_px * (bits + 2)
    img = cv2.aruco.generateImageMarker(d, int(marker_id), inner, borderBits=1)
    m = int(round(margin_modules * module_px))
    return np.asarray(cv2.copyMakeBorder(img, m, m, m, m, cv2.BORDER_CONSTANT, value=255), np.uint8)


def marker_corners_marker(size: float) -> Array:
    """The black square's corners in the marker frame (4, 3) [m], in ArUco order.

    Top-left, top-right, bottom-right, bottom-left as seen facing the marker:
    (-L/2, L/2, 0), (L/2, L/2, 0), (L/2, -L/2, 0), (-L/2, -L/2, 0); what
    ``cv2.SOLVEPNP_IPPE_SQUARE`` expects.
    """
    h = 0.5 * float(size)
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


# --------------------------------------------------------------------------- registry


def _definition_from_table(name: str, table: Mapping[str, Any], source: str) -> MarkerDefinition:
    where = f"{source} [markers.{name}]"
    if not isinstance(table, Mapping):
        raise SceneError(f"{where}: expected a table, got {type(table).__name__}")
    unknown = set(table) - _DEFINITION_KEYS
    if unknown:
        raise SceneError(
            f"{where}: unknown keys {sorted(unknown)}, expected some of {sorted(_DEFINITION_KEYS)}"
        )
    missing = {"dictionary", "id", "size"} - set(table)
    if missing:
        raise SceneError(f"{where}: missing keys {sorted(missing)}")
    placement = table.get("placement", {})
    if not isinstance(placement, Mapping):
        raise SceneError(f"{where}: placement: expected a table, got {placement!r}")
    d = MarkerDefinition(
        name=name,
        dictionary=table["dictionary"],
        id=table["id"],
        size=table["size"],
        margin_modules=table.get("margin_modules", 1.0),
        placement=dict(placement),
        description=str(table.get("description", "")),
        source=source,
    )
    try:
        _check_id(d.dictionary, d.id, where)
    except VisionError as e:
        raise SceneError(f"{where}: dictionary: {e}") from None
    return d


def load_markers(path: str | Path) -> dict[str, MarkerDefinition]:
    """Read a marker registry (TOML with a ``[markers.<name>]`` table per marker).

    Raises FileNotFoundError for a missing file and SceneError (naming the file and the key)
    for a malformed one; ids must be unique within a dictionary.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"marker registry not found: {path}")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{path}: not valid TOML: {e}") from None
    unknown = set(data) - {"markers"}
    if unknown:
        raise SceneError(f"{path}: unknown top-level keys {sorted(unknown)}, expected [markers.*]")
    tables = data.get("markers")
    if not isinstance(tables, Mapping) or not tables:
        raise SceneError(f"{path}: expected at least one [markers.<name>] table")
    out = {name: _definition_from_table(name, t, str(path)) for name, t in tables.items()}
    seen: dict[tuple[str, int], str] = {}
    for d in out.values():
        key = (d.dictionary, d.id)
        if key in seen:
            raise SceneError(
                f"{path}: [markers.{d.name}] reuses {d.dictionary} id {d.id} of "
                f"[markers.{seen[key]}]; each marker needs its own id"
            )
        seen[key] = d.name
    return out


# --------------------------------------------------------------------------- placement


def _vec3(v: Any, where: str, key: str) -> Array:
    a = np.asarray(v, dtype=float) if isinstance(v, list | tuple) else np.full(1, np.nan)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) == 0:
        raise SceneError(f"{where}: {key}: expected a non-zero 3-vector [x, y, z], got {v!r}")
    return a


def placement_T_object_marker(
    placement: Mapping[str, Any], surface: Surface | None, *, where: str = "marker"
) -> Array:
    """``T_object_marker`` (4, 4) from a placement rule (see the module docstring).

    ``surface`` may be None only for an explicit ``T_object_marker``."""
    unknown = set(placement) - _PLACEMENT_KEYS
    if unknown:
        raise SceneError(
            f"{where}: placement: unknown keys {sorted(unknown)}, "
            f"expected some of {sorted(_PLACEMENT_KEYS)}"
        )
    if "T_object_marker" in placement:
        others = set(placement) - {"T_object_marker"}
        if others:
            raise SceneError(
                f"{where}: T_object_marker is explicit; drop the placement keys {sorted(others)}"
            )
        T = np.asarray(placement["T_object_marker"], dtype=float)
        try:
            from .geometry import check_transform

            return check_transform(T, name=f"{where}: T_object_marker")
        except ValueError as e:
            raise SceneError(str(e)) from None
    if "face" in placement and "direction" in placement:
        raise SceneError(f"{where}: give either face or direction, not both")
    if "face" in placement:
        face = placement["face"]
        if not isinstance(face, str) or face not in FACE_DIRECTIONS:
            raise SceneError(
                f"{where}: face: expected one of {sorted(FACE_DIRECTIONS)}, got {face!r}"
            )
        direction = np.array(FACE_DIRECTIONS[face])
    elif "direction" in placement:
        direction = _vec3(placement["direction"], where, "direction")
    else:
        raise SceneError(f"{where}: placement needs T_object_marker, face or direction")
    if surface is None:
        raise SceneError(f"{where}: a face/direction placement needs the object's surface")
    direction = direction / np.linalg.norm(direction)
    gap = placement.get("gap", DEFAULT_GAP)
    if not isinstance(gap, int | float) or not (0 <= gap < 0.05):
        raise SceneError(f"{where}: gap: expected a distance in [0, 0.05) m, got {gap!r}")
    far = 10.0 * max(float(surface.characteristic_size()), 1e-3)
    ps, ns = surface.closest_points(direction[None, :] * far)
    p, n = ps[0], ns[0] / np.linalg.norm(ns[0])
    if "up" in placement:
        up = _vec3(placement["up"], where, "up")
    else:
        up = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    y = up - (up @ n) * n
    if np.linalg.norm(y) < 1e-6:
        raise SceneError(f"{where}: up {up.tolist()} is along the label normal {n.tolist()}")
    y /= np.linalg.norm(y)
    x = np.cross(y, n)
    R = np.column_stack([x, y, n])
    rot = placement.get("rotation_deg", 0.0)
    if not isinstance(rot, int | float):
        raise SceneError(f"{where}: rotation_deg: expected a number, got {rot!r}")
    R = R @ axis_angle_to_R([0.0, 0.0, 1.0], np.radians(rot))
    offset = placement.get("offset", [0.0, 0.0])
    off = np.asarray(offset, dtype=float) if isinstance(offset, list | tuple) else np.zeros(0)
    if off.shape != (2,) or not np.all(np.isfinite(off)):
        raise SceneError(f"{where}: offset: expected [u, v] in metres, got {offset!r}")
    centre = p + gap * n + R[:, 0] * off[0] + R[:, 1] * off[1]
    return make_T(R, centre)


def _check_fits(d: MarkerDefinition, surface: Surface, T: Array, where: str) -> None:
    """The label's corners must lie over the object: within a few mm of its surface."""
    h = 0.5 * d.label_size
    corners = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], dtype=float)
    ps = corners @ T[:3, :3].T + T[:3, 3]
    q, _ = surface.closest_points(ps)
    dist = np.linalg.norm(ps - q, axis=1)
    limit = 0.1 * d.label_size + 0.002
    if np.any(dist > limit):
        raise SceneError(
            f"{where}: the {d.label_size * 1000:.1f} mm label (marker {d.size * 1000:.1f} mm plus "
            f"quiet zone) overhangs the object: its corners are up to {dist.max() * 1000:.1f} mm "
            f"off the surface (at most {limit * 1000:.1f} mm); use a smaller size or another face"
        )


def check_on_surface(
    m: MarkerSpec, surface: Surface | None, *, where: str, tol: float = 0.003
) -> None:
    """A marker must sit on the object: its square's centre and corners within ``tol`` +
    10 % of its side [m] of the surface, its face (marker +z) pointing out of it (within 60 deg
    of the surface normal there). Raises SceneError naming ``where`` otherwise (a marker placed
    off the object would give vision a pose that no camera could ever measure)."""
    if surface is None:
        return
    T = m.T_object_marker
    ps = np.vstack([T[:3, 3], marker_corners_marker(m.size) @ T[:3, :3].T + T[:3, 3]])
    q, ns = surface.closest_points(ps)
    dist = np.linalg.norm(ps - q, axis=1)
    limit = tol + 0.1 * m.size
    if dist[0] > tol or np.any(dist[1:] > limit):
        raise SceneError(
            f"{where}: marker {m.dictionary} id {m.id} is off the object's surface: its centre "
            f"is {dist[0] * 1000:.1f} mm and a corner up to {dist[1:].max() * 1000:.1f} mm from "
            f"it (expected at most {tol * 1000:.1f} mm and {limit * 1000:.1f} mm)"
        )
    n = ns[0] / max(float(np.linalg.norm(ns[0])), 1e-12)
    cos = float(n @ T[:3, 2])
    if cos < 0.5:
        raise SceneError(
            f"{where}: marker {m.dictionary} id {m.id} does not face out of the object: its "
            f"+z axis is {np.degrees(np.arccos(np.clip(cos, -1, 1))):.0f} deg from the surface "
            "normal (expected at most 60 deg)"
        )


def place_marker(
    d: MarkerDefinition, surface: Surface | None, *, check_fit: bool = True
) -> MarkerSpec:
    """Resolve a definition's placement on ``surface`` into a MarkerSpec.

    With ``check_fit`` (default) a label that overhangs the object raises SceneError.
    """
    where = f"{d.source or 'marker'} [{d.name}]"
    T = placement_T_object_marker(d.placement, surface, where=where)
    if check_fit and surface is not None and "T_object_marker" not in d.placement:
        _check_fits(d, surface, T, where)
    return MarkerSpec(dictionary=d.dictionary, id=d.id, size=float(d.size), T_object_marker=T)


def marker_from_table(
    table: Mapping[str, Any],
    surface: Surface | None,
    *,
    base_dir: str | Path = ".",
    where: str = "[marker]",
) -> MarkerSpec:
    """A scene's or session's ``[marker]`` table -> MarkerSpec.

    By reference: ``file`` (a registry, relative to ``base_dir``) and ``name``; any of
    ``dictionary``, ``id``, ``size``, ``margin_modules`` and placement keys given beside them
    override the entry. Inline: ``dictionary``, ``id``, ``size`` and either ``T_object_marker``
    or placement keys (``face``/``direction``, ``up``, ``gap``, ``rotation_deg``, ``offset``).
    """
    if not isinstance(table, Mapping):
        raise SceneError(f"{where}: expected a table, got {type(table).__name__}")
    allowed = {"file", "name"} | _DEFINITION_KEYS | _PLACEMENT_KEYS
    unknown = set(table) - allowed
    if unknown:
        raise SceneError(
            f"{where}: unknown keys {sorted(unknown)}, expected some of {sorted(allowed)}"
        )
    base: dict[str, Any] = {}
    source = where
    if "file" in table or "name" in table:
        if "file" not in table or "name" not in table:
            raise SceneError(f"{where}: a reference needs both file and name")
        path = Path(base_dir) / str(table["file"])
        registry = load_markers(path)
        name = table["name"]
        if not isinstance(name, str) or name not in registry:
            raise SceneError(
                f"{where}: name: {path} has no marker {name!r}; it has {sorted(registry)}"
            )
        d0 = registry[name]
        base = {
            "dictionary": d0.dictionary,
            "id": d0.id,
            "size": d0.size,
            "margin_modules": d0.margin_modules,
            "placement": dict(d0.placement),
        }
        source = f"{where} ({path} [markers.{name}])"
    placement = dict(base.get("placement", {}))
    if isinstance(table.get("placement"), Mapping):
        placement = dict(table["placement"])
    overrides = {k: table[k] for k in _PLACEMENT_KEYS if k in table}
    if overrides:
        placement = overrides if ("T_object_marker" in overrides) else {**placement, **overrides}
        if "face" in overrides:
            placement.pop("direction", None)
        if "direction" in overrides:
            placement.pop("face", None)
    merged = {
        **base,
        **{k: table[k] for k in ("dictionary", "id", "size", "margin_modules") if k in table},
    }
    missing = {"dictionary", "id", "size"} - set(merged)
    if missing:
        raise SceneError(f"{where}: missing keys {sorted(missing)} (or give file and name)")
    merged["placement"] = placement
    merged.pop("description", None)
    d = _definition_from_table(str(table.get("name", "inline")), merged, source)
    return place_marker(d, surface)
