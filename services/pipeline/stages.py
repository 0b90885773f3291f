"""The stage functions the workers run: each reads its inputs through the StageContext and writes its outputs."""
from __future__ import annotations

import json

from services.pipeline.methods import GenerationFailed, MethodUnavailable, glb_extras, reported
from services.pipeline.rigging import make_skeleton, make_weights
from services.pipeline.runner import Cancelled, StageContext, StageFailed

GLB = "model/gltf-binary"


def _method(fn, *args, **kwargs):
    try:
        return fn(*args, **kwargs)
    except MethodUnavailable as exc:
        raise StageFailed("model_unavailable", str(exc)) from None
    except GenerationFailed as exc:
        raise StageFailed("generation_failed", str(exc)) from None


def _encode(encode_glb, *args, **kwargs) -> bytes:
    """encode_glb, with a texture image that cannot be decoded (truncated, corrupt, a decompression bomb) failing
    the job with mesh_invalid rather than internal_error: it is the input's fault, and retrying cannot help."""
    from PIL import Image

    try:
        return encode_glb(*args, **kwargs)[0]
    except (OSError, Image.DecompressionBombError) as exc:
        raise StageFailed("mesh_invalid", f"the mesh's texture image cannot be decoded: {exc}") from None


def _mesh_input(ctx: StageContext):
    from services.assets.mesh_io import load_mesh

    path, upload = ctx.fetch_upload(ctx.job.inputs["mesh"])
    lim = ctx.settings.limits
    return load_mesh(path, file_type=upload.format, max_vertices=lim.mesh_vertices, max_faces=lim.mesh_faces)


def skeleton_stage(ctx: StageContext) -> None:
    from services.assets.rignet import format_rignet

    mesh = _mesh_input(ctx)
    ctx.progress(10)
    rig, chosen = _method(make_skeleton, mesh, ctx.options.get("skeleton", "auto"),
                          max_joints=int(ctx.options.get("max_joints", 64)),
                          decoding=ctx.options.get("skeleton_decoding", "constrained"), settings=ctx.settings)
    ctx.progress(90)
    ctx.put_output("skeleton.txt", "skeleton", "text/plain", format_rignet(rig).encode(), made_by=chosen)


def skin_stage(ctx: StageContext) -> None:
    from services.assets.glb_writer import encode_glb
    from services.assets.gltf_validator import assert_valid, validate_glb
    from services.assets.rignet import format_rignet, parse_rignet

    mesh = _mesh_input(ctx)
    job = ctx.store.get_job_by_id(ctx.job.id)
    rig = parse_rignet(ctx.fetch_output("skeleton.txt", job).read_text())
    ctx.progress(10)
    rig.weights, chosen = _method(make_weights, mesh, rig, ctx.options.get("skin", "auto"), settings=ctx.settings)
    rig.validate(num_vertices=len(mesh.vertices))
    ctx.progress(70)
    # the GLB says what made it, as the job's outputs do (skin only when an earlier version made the skeleton)
    skeleton = next(o for o in job.outputs if o["name"] == "skeleton.txt")
    extras = glb_extras({"skeleton": reported(skeleton), "skin": chosen.as_dict()})
    data = _encode(encode_glb, mesh, rig, influences=int(ctx.options.get("influences", 4)), extras=extras)
    # The output gate: nothing that fails the Khronos validator is ever published.
    assert_valid(validate_glb(data))
    ctx.progress(95)
    ctx.put_output("rig.txt", "rig", "text/plain", format_rignet(rig).encode(), made_by=chosen)
    ctx.put_output("rigged.glb", "rigged_mesh", GLB, data, made_by=chosen)


def animate_stage(ctx: StageContext) -> None:
    from services.animation.api import Cancelled as AnimationCancelled, animate
    from services.assets.glb_writer import encode_glb
    from services.assets.gltf_reader import read_skinned
    from services.assets.gltf_validator import assert_valid, validate_glb

    rig_ref = ctx.job.inputs.get("rig")
    if ctx.job.type == "pipeline":
        rig_path = ctx.fetch_output("rigged.glb")
    elif ctx.store.get_upload(ctx.job.tenant_id, rig_ref) is not None:
        rig_path, _ = ctx.fetch_upload(rig_ref)
    else:
        rig_job = ctx.store.get_job(ctx.job.tenant_id, rig_ref)
        if rig_job is None or rig_job.status != "succeeded":
            raise StageFailed("invalid_input", f"{rig_ref} is neither a rigged upload nor a succeeded rig job")
        rig_path = ctx.fetch_output("rigged.glb", job=rig_job)
    asset = read_skinned(rig_path)
    video_path, _ = ctx.fetch_upload(ctx.job.inputs["video"])
    opts = ctx.options
    depth = _depth_model(ctx) if opts.get("depth_model") else None
    try:
        motion, report, preview = animate(
            asset.mesh, asset.rig, video_path, camera=opts.get("camera", "auto"), fps=float(opts.get("fps", 10)),
            max_seconds=float(opts.get("max_seconds", 5)), progress=lambda p: ctx.progress(p * 0.95),
            should_cancel=ctx.should_cancel, workdir=ctx.workdir, depth=depth)
    except AnimationCancelled:
        raise Cancelled() from None
    ctx.check_cancel()
    # the rig's asset.extras go on (ours: what made the skeleton and the weights)
    data = _encode(encode_glb, asset.mesh, asset.rig, motion=motion, extras=asset.extras)
    assert_valid(validate_glb(data))
    ctx.put_output("animated.glb", "animated_mesh", GLB, data)
    ctx.put_output("preview.mp4", "preview_video", "video/mp4", preview)
    ctx.put_output("report.json", "report", "application/json", json.dumps(report).encode())


def _depth_model(ctx: StageContext):
    from services.animation.depth import DepthModel, DepthModelConfig, DepthModelError
    from services.pipeline.methods import depth_model_path

    path = _method(depth_model_path, ctx.options["depth_model"], ctx.settings)
    try:
        return DepthModel(path, DepthModelConfig(output=ctx.options.get("depth_output", "disparity")))
    except DepthModelError as exc:
        raise StageFailed("model_unavailable", str(exc)) from None


def render_stage(ctx: StageContext) -> None:
    from services.assets.preview import render_first_frames, to_png

    mesh = _mesh_input(ctx)
    opts = ctx.options
    images = render_first_frames(mesh, size=(int(opts.get("width", 512)), int(opts.get("height", 512))),
                                 cameras=opts.get("cameras"))
    for i, (name, image) in enumerate(images.items()):
        ctx.put_output(f"render_{name}.png", "first_frame", "image/png", to_png(image))
        ctx.progress(100 * (i + 1) / len(images))


STAGE_FUNCTIONS = {"skeleton": skeleton_stage, "skin": skin_stage, "animate": animate_stage, "render": render_stage}
