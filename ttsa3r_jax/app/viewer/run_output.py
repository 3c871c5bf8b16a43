"""The reader of a ``ttsa3r run`` output directory (``run_info.json``, ``predictions.npz``, ``images/``) that the viewer
and the Rerun recording share; it needs no optional extra."""

from __future__ import annotations

import dataclasses
import json
import zipfile
from pathlib import Path

import numpy as np

from ...errors import UserError
from ..run_writer import RUN_INFO_NAME, export_intrinsics, is_run_output

__all__ = ["RunOutput", "npz_arrays", "REQUIRED"]

#: the predictions a run output must hold
REQUIRED = ("pts3d_in_self_view", "conf_self", "cam_to_world", "intrinsics", "focal")


def npz_arrays(path: Path) -> dict[str, np.ndarray]:
    """Read-only memory maps of the members of an uncompressed ``.npz`` (what ``ttsa3r run`` writes); compressed
    members are loaded. Arrays are only read where they are sliced, so a long run costs no memory up front."""
    out: dict[str, np.ndarray] = {}
    with zipfile.ZipFile(path) as zf, open(path, "rb") as f:
        for info in zf.infolist():
            if not info.filename.endswith(".npy"):
                continue
            key = info.filename[:-4]
            if info.compress_type != zipfile.ZIP_STORED:
                with zf.open(info) as member:
                    out[key] = np.lib.format.read_array(member, allow_pickle=False)
                continue
            f.seek(info.header_offset)
            local = f.read(30)
            if local[:4] != b"PK\x03\x04":
                raise UserError(f"{path}: corrupt zip member {info.filename}")
            name_len, extra_len = int.from_bytes(local[26:28], "little"), int.from_bytes(local[28:30], "little")
            f.seek(info.header_offset + 30 + name_len + extra_len)
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
            if dtype.hasobject:
                raise UserError(f"{path}: member {key} holds Python objects")
            if int(np.prod(shape)) == 0:
                out[key] = np.zeros(shape, dtype)
            else:
                out[key] = np.memmap(
                    path, dtype=dtype, mode="r", offset=f.tell(), shape=tuple(shape), order="F" if fortran else "C"
                )
    return out


@dataclasses.dataclass
class RunOutput:
    """What the viewer and the Rerun recording read from a ``ttsa3r run`` output directory.

    ``arrays``: memory maps of ``predictions.npz``; ``cam_to_world`` (T,4,4) float64; ``intrinsics`` (T,3,3): the
    exports' intrinsics (60-degree focal where the model's was unusable); ``conf_threshold``/``stride``: the run's
    point-cloud options."""

    path: Path
    info: dict
    arrays: dict
    cam_to_world: np.ndarray
    intrinsics: np.ndarray
    num_frames: int
    height: int
    width: int
    conf_threshold: float
    stride: int

    @classmethod
    def open(cls, path) -> RunOutput:
        """Open ``path``; UserError / FileNotFoundError (one line) when it is not a complete run output."""

        path = Path(path).expanduser()
        if not path.exists():
            raise FileNotFoundError(f"no such directory: {path}")
        if not path.is_dir():
            raise NotADirectoryError(f"not a directory: {path} (expected a 'ttsa3r run' output directory)")
        if not is_run_output(path):
            raise UserError(
                f"{path} is not a 'ttsa3r run' output directory (no {RUN_INFO_NAME} written by 'ttsa3r run')"
            )
        info = json.loads((path / RUN_INFO_NAME).read_text())
        npz = path / "predictions.npz"
        if not npz.is_file():
            raise FileNotFoundError(f"{path}: predictions.npz is missing (incomplete run output)")
        try:
            arrays = npz_arrays(npz)
        except (zipfile.BadZipFile, OSError, ValueError) as err:
            raise UserError(f"{npz}: unreadable ({err})") from None
        missing = [k for k in REQUIRED if k not in arrays]
        if missing:
            raise UserError(f"{npz} lacks {', '.join(missing)} (not written by 'ttsa3r run'?)")
        if arrays["pts3d_in_self_view"].ndim != 4 or arrays["pts3d_in_self_view"].shape[-1] != 3:
            raise UserError(
                f"{npz}: pts3d_in_self_view has shape {arrays['pts3d_in_self_view'].shape}, expected (T, H, W, 3)"
            )
        t, h, w, _ = arrays["pts3d_in_self_view"].shape
        for key in ("conf_self", "cam_to_world", "intrinsics", "focal"):
            if arrays[key].shape[0] != t:
                raise UserError(f"{npz}: {key} has {arrays[key].shape[0]} frames, pts3d_in_self_view {t}")
        if t == 0:
            raise UserError(f"{npz}: no frames")
        c2w = np.asarray(arrays["cam_to_world"], np.float64)
        k, _ = export_intrinsics(np.asarray(arrays["focal"]), np.asarray(arrays["intrinsics"]), h, w)
        for i in range(t):
            if not (path / "images" / f"frame_{i:05d}.png").is_file():
                raise FileNotFoundError(f"{path}: images/frame_{i:05d}.png is missing (incomplete run output)")
        opts = info.get("options", {}) if isinstance(info.get("options"), dict) else {}
        return cls(
            path=path,
            info=info,
            arrays=arrays,
            cam_to_world=c2w,
            intrinsics=k,
            num_frames=t,
            height=h,
            width=w,
            conf_threshold=float(opts.get("conf_threshold", 1.5)),
            stride=int(opts.get("stride", 2)),
        )

    def image(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB input frame ``i`` (model resolution)."""
        import cv2

        bgr = cv2.imread(str(self.path / "images" / f"frame_{i:05d}.png"), cv2.IMREAD_COLOR)
        if bgr is None:
            raise UserError(f"{self.path}: cannot read images/frame_{i:05d}.png")
        return np.ascontiguousarray(bgr[..., ::-1])

    def has(self, key: str) -> bool:
        return key in self.arrays and self.arrays[key].shape[:1] == (self.num_frames,)

    def world_points(self, i: int, source: str = "pts3d_in_self_view", stride: int = 1) -> np.ndarray:
        """(h, w, 3) float32 world points of frame ``i`` (pixel stride ``stride``): ``pts3d_in_other_view`` as
        predicted, or ``pts3d_in_self_view`` moved by the frame's ``cam_to_world``."""
        p = np.asarray(self.arrays[source][i, ::stride, ::stride], np.float64)
        if source == "pts3d_in_self_view":
            c2w = self.cam_to_world[i]
            p = p @ c2w[:3, :3].T + c2w[:3, 3]
        return p.astype(np.float32)
