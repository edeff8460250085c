"""Turning a job's stored inputs back into files for `pipeline.io.load_inputs`.

The API stores uploads under server-chosen names (`InputFile.stored_as`); here they are
copied into the job's work area, masks under their instance names (checked again, so a
record edited by hand cannot smuggle a path in). Text jobs render their scene folder
(or, with `text.backend=diffusion`, generate their panorama) from the prompt here
instead. The pipeline's messages name the files it read, which are work-area paths
here: `public_text` puts the uploaded names back (the file name as uploaded, the
field, or the zip member) so no message shows the server's folders. A job of several
views (a scene zip with several panoramas, or repeated panorama fields named by view with
boxes keyed by view, laid out here as a scene folder) comes back as its
`MultiViewFolder`, which the worker composes fused (`pipeline.multiview.compose`).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from pipeline.config import PipelineConfig
from pipeline.errors import Pano3DError
from service.schemas import Job, TextRequestInfo
from service.storage import Storage, check_free_space, job_key
from worker.scenezip import ZipLimits, extract_scene_zip, unpacked_size

if TYPE_CHECKING:
    from pipeline.multiview.views import MultiViewFolder
    from pipeline.scene import SceneInputs

#: A mask upload's file name: the instance name + .png (conventions, scene folders).
MASK_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,99}\.png$")
#: load_inputs keyword of each single-file slot.
FILE_SLOTS = ("label_map", "labels", "coco", "boxes", "depth", "poses")


def public_names(job: Job, folder: Path, data_dir: Path | None = None) -> list[tuple[str, str]]:
    """(server path, what the client calls it) for a job's inputs in `folder`, its work
    area (the folder's parent) and the data folder, longest path first, each path both
    as given and resolved."""
    pairs = [(folder / "scene", "the scene zip"), (folder / "masks", "the masks field")]
    for item in job.inputs:
        name = item.filename or item.slot
        if item.slot == "masks":
            pairs.append((folder / "masks" / name, name))
        pairs.append((folder / item.stored_as, name))
    out = []
    for path, name in pairs:
        for text in {str(path), str(path.resolve())}:
            out.append((text + "/", "" if name == "the scene zip" else name + "/"))
            out.append((text, name))
    for server_folder, name in ((folder.parent, "the job's work area"), (data_dir, "the server's data folder")):
        if server_folder is not None:
            out += [(str(server_folder.resolve()), name), (str(server_folder), name)]
    return sorted(out, key=lambda p: -len(p[0]))


def public_text(text: str, names: list[tuple[str, str]]) -> str:
    """`text` with every work-area path replaced by the client's name for it."""
    for path, name in names:
        text = text.replace(path, name)
    return text


def prepare_inputs(
    job: Job,
    storage: Storage,
    folder: Path,
    config: PipelineConfig,
    on_text: Callable[[TextRequestInfo], None],
    zip_limits: ZipLimits,
    disk_reserve: int = 0,
) -> SceneInputs | MultiViewFolder:
    """SceneInputs of `job` (the MultiViewFolder of a job of several views), its files
    copied (or, for text, rendered) into `folder`; their warnings and errors name the
    files as uploaded.

    on_text: called with the text request once the prompt's layout is known.
    zip_limits: bounds of a scene zip (checked by the API already; again here, since
    the stored zip is the worker's input whatever wrote it).
    disk_reserve: free bytes the disk must keep after the inputs are copied (and a
    scene zip unpacked); InsufficientStorage otherwise.
    """
    check_free_space(folder.parent, sum(i.size for i in job.inputs), disk_reserve, "the job's input files")
    names = public_names(job, folder)
    try:
        inputs = _prepare(job, storage, folder, config, on_text, zip_limits, disk_reserve)
    except Pano3DError as exc:
        raise Pano3DError(public_text(str(exc), names)) from None
    from pipeline.scene import SceneInputs

    if isinstance(inputs, SceneInputs):
        inputs.warnings[:] = [public_text(w, names) for w in inputs.warnings]
        inputs.skipped[:] = [(n, public_text(why, names)) for n, why in inputs.skipped]
    return inputs


def _prepare(
    job: Job,
    storage: Storage,
    folder: Path,
    config: PipelineConfig,
    on_text: Callable[[TextRequestInfo], None],
    zip_limits: ZipLimits,
    disk_reserve: int,
) -> SceneInputs | MultiViewFolder:
    from pipeline.io import load_inputs
    from pipeline.multiview.views import is_multi_view, scan_views

    files: dict[str, str] = {}  # load_inputs keyword (a form field of the upload) -> local path
    if job.kind == "text":
        if job.text is None:
            raise Pano3DError("a text job without its text request")
        source = render_prompt(job.text, folder / "scene", on_text, config)
    else:
        source = None
        masks = folder / "masks"
        views = sum(item.slot == "panorama" for item in job.inputs) > 1
        for item in job.inputs:
            local = storage.download(job_key(job.id, "inputs", item.stored_as), folder / item.stored_as)
            if item.slot == "panorama" and views:
                source = _view_folder(folder / "scene", item.filename, local)
            elif item.slot == "panorama":
                source = local
            elif item.slot == "scene":
                check_free_space(folder, unpacked_size(local), disk_reserve, "the unpacked scene zip")
                source = extract_scene_zip(local, folder / "scene", zip_limits)
            elif item.slot == "masks":
                if not item.filename or not MASK_NAME.match(item.filename):
                    raise Pano3DError(f"mask file name {item.filename!r} is not <instance>.png")
                masks.mkdir(parents=True, exist_ok=True)
                local.replace(masks / item.filename)
                files["masks"] = str(masks)
            elif item.slot in FILE_SLOTS:
                files[item.slot] = str(local)
        if source is None:
            raise Pano3DError("the job has neither a panorama nor a scene zip")
        for slot in ("boxes", "poses") if views else ():  # keyed by view (the API checked)
            if slot in files:
                Path(files.pop(slot)).replace(Path(source) / f"{slot}.json")
        if is_multi_view(source):
            return scan_views(source)
    return load_inputs(
        str(source),
        masks=files.get("masks"),
        label_map=files.get("label_map"),
        labels=files.get("labels"),
        coco=files.get("coco"),
        boxes=files.get("boxes"),
        depth=files.get("depth"),
        config=config.inputs,
        detect=config.segment.detects,
    )


def _view_folder(scene: Path, filename: str | None, local: Path) -> Path:
    """A multi-view upload's panorama moved to scene/panoramas/<view>.<ext> (the view is
    its upload's file name, which the API checked); returns the scene folder."""
    view = (filename or "").rsplit(".", 1)[0]
    if not view or not MASK_NAME.match(view + ".png"):
        raise Pano3DError(f"panorama file name {filename!r} is not <view>.png or .jpg")
    (scene / "panoramas").mkdir(parents=True, exist_ok=True)
    local.replace(scene / "panoramas" / f"{view}{local.suffix}")
    return scene


def render_prompt(
    text: TextRequestInfo, folder: Path, on_text: Callable[[TextRequestInfo], None], config: PipelineConfig
) -> Path:
    """The job's input made from its prompt: with `text.backend=procedural` the procedural
    room (CPU) as a scene folder; with `diffusion` the generated panorama alone (its
    objects are found by the detecting segmenter the config must select)."""
    if config.text.backend == "diffusion":
        import cv2

        from models.generation.diffusion import generate

        rgb = generate(
            text.prompt,
            text.seed,
            text.size,
            steps=config.text.steps,
            guidance=config.text.guidance,
            device=config.device,
        )
        # Where a procedural scene folder has its panorama, which the job publishes as panorama.png.
        path = folder / "panoramas" / "pano.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(path), rgb[..., ::-1])
        return path
    from pipeline.synth.scene import scene_from_prompt, write_scene

    scene, parsed = scene_from_prompt(text.prompt, text.seed, size=text.size)
    write_scene(scene, folder, extra={"prompt": text.prompt, "parsed": parsed})
    on_text(text.model_copy(update={"parsed": parsed}))
    return folder
