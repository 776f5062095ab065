"""Official checkpoints in and out: ogc-ref networks as the official scripts' `.pth`, and back.

* `export_official(src, out)`: an ogc-ref checkpoint (training `.npz`, run folder, or a
  `segnet.save` file) -> `out` (`.pth` / `.pth.tar`, `{"model_state": state_dict}` as the official
  `utils/pytorch_util.checkpoint_state` writes and `test_seg.py` / `oa_icp.py` read) and the
  official YAML fragment beside it (`dataset:` + `segnet:` block, `official_config.to_yaml`).
* `load_model(path, segnet_spec=None)`: (params, net_cfg, n_points) from any checkpoint: ogc-ref's own,
  or an official `.pth` whose architecture comes from segnet_spec (a name or a YAML config) or from
  the YAML beside it.

Files are written atomically: to temporary files in the target folder, then renamed, so a failure
leaves no file behind. Writing and reading `.pth` needs torch (the `torch` extra).
"""

from __future__ import annotations

import os
import tempfile
import zipfile
from pathlib import Path

import numpy

from . import official_config, segnet, train

__all__ = [
    "PTH_SUFFIXES",
    "is_official",
    "yaml_beside",
    "checkpoint_state",
    "export_official",
    "load_own",
    "load_official",
    "load_model",
]

PTH_SUFFIXES = (".pth", ".pth.tar")


def is_official(path) -> bool:
    """Whether `path` names an official PyTorch checkpoint (by its suffix, PTH_SUFFIXES)."""
    return os.fspath(path).endswith(PTH_SUFFIXES)


def yaml_beside(path) -> Path:
    """The YAML fragment path for checkpoint `path`: `X.pth` / `X.pth.tar` -> `X.yaml`."""
    p = os.fspath(path)
    for suffix in sorted(PTH_SUFFIXES, key=len, reverse=True):
        if p.endswith(suffix):
            return Path(p[: -len(suffix)] + ".yaml")
    raise ValueError(f"path must end in {' or '.join(PTH_SUFFIXES)}, got {p!r}")


def checkpoint_state(params, cfg: segnet.SegNetConfig) -> dict:
    """`{"model_state": {official name: float32 array}}` for params of network cfg.

    The dict the official scripts save and load (with the arrays as tensors). ValueError if cfg
    has no official counterpart or params do not fit cfg.
    """
    official_config.official_name(cfg)
    checked = segnet.load_official_state_dict(segnet.to_official_state_dict(params), cfg)
    return {"model_state": checked}


def _tmp_beside(path: Path) -> str:
    """An empty temporary file in path's folder, with the permissions a new file gets there
    (mkstemp makes it private, 0600; the checkpoint is meant to be shared with a GPU cluster)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    return tmp


def export_official(src, out, yaml_out=None) -> dict:
    """Write the ogc-ref checkpoint `src` as an official checkpoint `out` plus its YAML fragment.

    src: a training checkpoint `.npz` (or its run folder: best.npz) or a `segnet.save` file.
    out: the `.pth` / `.pth.tar` to write; yaml_out: the fragment (default `yaml_beside(out)`).
    Returns {"pth", "yaml", "segnet" (official name), "n_params", "n_points"} (n_points: the
    subsample size src was trained for, 0 = whole clouds). Raises ValueError, writing nothing,
    when the network has no official counterpart or torch is missing.
    """
    if is_official(src):
        raise ValueError(f"{src} is already an official checkpoint (src: an ogc-ref .npz or run folder)")
    out = Path(out)
    if not is_official(out):
        raise ValueError(f"out must end in {' or '.join(PTH_SUFFIXES)}, got {str(out)!r}")
    yaml_out = yaml_beside(out) if yaml_out is None else Path(yaml_out)
    if yaml_out.resolve() == out.resolve():
        raise ValueError(f"yaml_out must differ from out, got {str(yaml_out)!r} for both")
    params, cfg, n_points = load_own(src)
    try:
        name = official_config.official_name(cfg)
    except ValueError as e:  # e.g. `lite`: the official scripts cannot build it
        raise ValueError(f"{src}: {e}; nothing written") from None
    state = checkpoint_state(params, cfg)
    try:
        import torch
    except ImportError as e:  # torch is an optional extra
        raise ValueError(
            "writing an official .pth checkpoint needs torch: pip install 'ogc-ref[torch]'"
        ) from e
    model_file, dataset = official_config.OFFICIAL[name]
    datasets = " / ".join(repr(d) for d, n in official_config.DATASETS.items() if n == name)
    comments = [
        f"ogc-ref export of {src} for {out.name}: the network of {model_file}.",
        f"The official config needs this segnet: block, with dataset: {datasets}.",
        "test_seg.py / oa_icp.py --round R read SAVE_PATH_R<R>/best.pth.tar (R 0: SAVE_PATH/best.pth.tar).",
    ]
    if n_points:
        comments.append(f"Trained on {n_points}-point subsamples; the official scripts feed whole clouds.")
    text = official_config.to_yaml(cfg, comments)
    tensors = {"model_state": {k: torch.from_numpy(v) for k, v in state["model_state"].items()}}
    for folder in {out.parent, yaml_out.parent}:
        folder.mkdir(parents=True, exist_ok=True)
    tmp_pth, tmp_yaml = _tmp_beside(out), _tmp_beside(yaml_out)
    try:
        torch.save(tensors, tmp_pth)
        with open(tmp_yaml, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp_pth, out)
        os.replace(tmp_yaml, yaml_out)
    finally:  # whatever was not renamed into place (an error on the way) is removed
        for tmp in (tmp_pth, tmp_yaml):
            if os.path.exists(tmp):
                os.unlink(tmp)
    n_params = sum(int(v.size) for v in state["model_state"].values())
    return {"pth": out, "yaml": yaml_out, "segnet": name, "n_params": n_params, "n_points": n_points}


def load_own(path):
    """(params, net_cfg, n_points) from an ogc-ref file: a training checkpoint `.npz` (or its run
    folder: best.npz; n_points = its TrainConfig.n_points) or a `segnet.save` file (n_points 0)."""
    p = Path(path)
    if p.is_dir() or not p.exists():
        return train.load_model(p)  # the folder's best.npz, or its FileNotFoundError
    try:
        with numpy.load(p, allow_pickle=False) as z:
            names = set(z.files)
    except (ValueError, OSError, zipfile.BadZipFile) as e:  # not an .npz: a pickle, text, torn zip
        raise ValueError(f"{p} is not an ogc-ref checkpoint (.npz): {e}") from None
    # the entries that identify the two formats (train.save_checkpoint, segnet.save)
    if "__meta__" in names:
        return train.load_model(p)
    if "__segnet_config__" in names:
        params, cfg = segnet.load(p)
        return params, cfg, 0
    raise ValueError(
        f"{p} is neither an ogc-ref training checkpoint nor a segnet.save file (official PyTorch "
        f"checkpoints must end in {' or '.join(PTH_SUFFIXES)})"
    )


def _architecture(path, spec) -> segnet.SegNetConfig:
    """The network of official checkpoint `path`: from spec (name / YAML) or the YAML beside it."""
    beside = yaml_beside(path)
    if spec is None:
        if not beside.is_file():
            raise ValueError(
                f"{path} is an official checkpoint: name its network (--segnet "
                f"{'|'.join(official_config.OFFICIAL)} or an official YAML config; there is no {beside})"
            )
        return official_config.read_yaml(beside)
    cfg = official_config.resolve(spec)
    if beside.is_file() and official_config.read_yaml(beside) != cfg:
        raise ValueError(
            f"segnet {spec!r} and {beside} describe different networks; pass the one {path} was "
            "trained with (or move the YAML away)"
        )
    return cfg


def load_official(path, cfg: segnet.SegNetConfig) -> dict:
    """Params from official checkpoint `path` for network cfg; ValueError listing the keys and
    shapes that differ (and which official network the file fits, if one does)."""
    sd = segnet.read_state_dict(path)
    try:
        return segnet.load_official_state_dict(sd, cfg)
    except ValueError as e:  # keys or shapes differ from cfg's
        fit = official_config.describe_fit({k: tuple(v.shape) for k, v in sd.items()})
        hint = f"; its shapes are those of {fit} (--segnet, or the YAML it was trained with)" if fit else ""
        raise ValueError(f"{path} does not fit {official_config.describe(cfg)}: {e}{hint}") from None


def load_model(path, segnet_spec=None):
    """(params, net_cfg, n_points) from any checkpoint, for evaluation, drawing, ICP.

    path: an official `.pth` / `.pth.tar` (network from segnet_spec — "sapien", "ogcdr", "kitti"
    or an official YAML config — or else from `yaml_beside(path)`; they must agree when both
    exist; n_points 0: the official code feeds whole clouds), or an ogc-ref file (`load_own`),
    which carries its own network (segnet_spec must be None).
    """
    if not is_official(path):
        if segnet_spec is not None:
            raise ValueError(
                f"segnet_spec (--segnet) applies to official checkpoints ({' or '.join(PTH_SUFFIXES)}); "
                f"{path} carries its own network"
            )
        return load_own(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint not found: {path}")
    cfg = _architecture(path, segnet_spec)
    return load_official(path, cfg), cfg, 0
