"""USD export: ``rig.usda`` / ``rig.usdc`` (a UsdSkel blend-shape rig) and ``.usdz`` packages.

A ``SkelRoot`` ``/Rig`` holding the ``Mesh`` ``/Rig/Face`` (``st`` primvar =
the OBJ-convention UVs, since USD's ``st`` runs bottom-up too; vertex
normals), one ``BlendShape`` per expression under the mesh (``offsets`` and
``normalOffsets`` in rig units), bound through ``SkelBindingAPI``, a
one-joint ``Skeleton`` ``/Rig/Skel`` and a ``SkelAnimation`` ``/Rig/Skel/Anim``
with ``blendShapes`` and zero ``blendShapeWeights``; ``metersPerUnit =
mm_per_unit / 1000``, ``upAxis = Y``.  A ``UsdPreviewSurface`` material reads
``textures/neutral.png`` (relative to the USD file, as written by
:func:`write_shapes` into the same folder).

Per-expression textures: each BlendShape has the asset attribute
``scanrig:texture`` (and ``customData["scanrig:texture"]``, the same path as a
string) naming ``textures/<name>.png`` beside the USD file (inside the package
for ``.usdz``); a client blends ``T0 + sum_k w_k (T_k - T0)`` with the
blend-shape weights.  ``/Rig``'s ``customData`` records ``scanrig:deltas``
(``"masked"``: targets equal ``Rig.evaluate({name: 1})``, masks baked in;
``"raw"``: unmasked) and ``scanrig:names`` (``"scan"`` / ``"arkit"``); each
BlendShape's ``customData["scanrig:name"]`` is the rig's own expression name.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .._version import __version__
from ..core import atomic_path, write_png
from ..rig import Rig
from .prepare import export_normals, prepared_rig


def _usd_name(name: str, used: set[str]) -> str:
    """A valid, unique USD prim name for an expression name."""
    base = re.sub(r"[^A-Za-z0-9_]", "_", name) or "shape"
    if base[0].isdigit():
        base = "_" + base
    out, i = base, 1
    while out in used:
        i += 1
        out = f"{base}_{i}"
    used.add(out)
    return out


def write_usd(path: str | Path, rig: Rig, *, texture: str | None = "textures/neutral.png", masked: bool = False,
              names: str = "scan", expression_textures: bool = False) -> None:
    """Write ``rig`` as a UsdSkel blend-shape rig (``.usda`` or ``.usdc``), atomically.

    Parameters
    ----------
    path : path-like
        ``.usda``, ``.usdc`` or ``.usd``.
    rig : Rig
    texture : str or None
        Path of the neutral texture relative to the USD file; the PNG is
        (re)written there too (the same file :func:`write_shapes` writes), so
        the stage's asset references always resolve.  ``None``: no material
        and no expression textures.
    masked : bool
        Bake the region masks into the blend shapes (and expression textures).
    names : {"scan", "arkit"}
        Blend-shape names (:func:`.names.arkit_names`).
    expression_textures : bool
        Also write each expression's ``textures/<name>.png`` beside the
        neutral texture (False: the caller does, as :func:`write_shapes` does in
        a build).
    """
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt  # heavy: usd-core, only when writing USD

    rig, info = prepared_rig(rig, masked=masked, names=names)
    path = Path(path)
    if path.suffix not in (".usda", ".usdc", ".usd"):
        raise ValueError(f"{path}: a USD file must end in .usda, .usdc or .usd")
    neutral = np.asarray(rig.neutral, dtype=np.float32)
    faces = np.asarray(rig.faces, dtype=np.int64)
    with atomic_path(path) as tmp:
        stage = Usd.Stage.CreateNew(str(tmp))
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(stage, float(rig.mm_per_unit) / 1000.0)
        stage.SetMetadata("comment", f"scanrig {__version__} blendshape rig; unit {rig.unit!r}")
        root = UsdSkel.Root.Define(stage, "/Rig")
        stage.SetDefaultPrim(root.GetPrim())
        root.GetPrim().SetCustomDataByKey("scanrig:deltas", info["deltas"])
        root.GetPrim().SetCustomDataByKey("scanrig:names", info["names"])

        mesh = UsdGeom.Mesh.Define(stage, "/Rig/Face")
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(neutral))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, dtype=np.int32)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.reshape(-1).astype(np.int32)))
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
        lo, hi = neutral.min(axis=0), neutral.max(axis=0)
        mesh.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]))
        n0 = export_normals(neutral, faces)
        mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(n0))
        mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
        st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                     UsdGeom.Tokens.vertex)
        st.Set(Vt.Vec2fArray.FromNumpy(np.asarray(rig.uv, dtype=np.float32)))

        used: set[str] = set()
        shape_paths = []
        tex_dir = Path(texture).parent.as_posix() if texture is not None else "textures"
        for i, (name, source) in enumerate(zip(rig.names, info["sourceNames"])):
            prim_path = mesh.GetPath().AppendChild(_usd_name(name, used))
            bs = UsdSkel.BlendShape.Define(stage, prim_path)
            shape = np.asarray(rig.shapes[i], dtype=np.float32)
            bs.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy((shape.astype(np.float64) - neutral).astype(np.float32)))
            bs.CreateNormalOffsetsAttr(Vt.Vec3fArray.FromNumpy(export_normals(shape, faces) - n0))
            bs.GetPrim().SetCustomDataByKey("scanrig:name", source)
            tex_rel = f"{tex_dir}/{name}.png"
            bs.GetPrim().SetCustomDataByKey("scanrig:texture", tex_rel)
            if texture is not None and expression_textures:
                write_png(path.parent / tex_rel, rig.textures[i])
                bs.GetPrim().CreateAttribute("scanrig:texture", Sdf.ValueTypeNames.Asset, custom=True).Set(
                    Sdf.AssetPath(f"./{tex_rel}"))
            shape_paths.append(prim_path)

        skel = UsdSkel.Skeleton.Define(stage, "/Rig/Skel")
        skel.CreateJointsAttr(Vt.TokenArray(["root"]))
        skel.CreateBindTransformsAttr(Vt.Matrix4dArray([Gf.Matrix4d(1.0)]))
        skel.CreateRestTransformsAttr(Vt.Matrix4dArray([Gf.Matrix4d(1.0)]))
        anim = UsdSkel.Animation.Define(stage, "/Rig/Skel/Anim")
        anim.CreateJointsAttr(Vt.TokenArray(["root"]))
        anim.CreateTranslationsAttr(Vt.Vec3fArray([Gf.Vec3f(0, 0, 0)]))
        anim.CreateRotationsAttr(Vt.QuatfArray([Gf.Quatf(1, 0, 0, 0)]))
        anim.CreateScalesAttr(Vt.Vec3hArray([Gf.Vec3h(1, 1, 1)]))
        tokens = [p.name for p in shape_paths]
        anim.CreateBlendShapesAttr(Vt.TokenArray(tokens))
        anim.CreateBlendShapeWeightsAttr(Vt.FloatArray(len(tokens)))
        UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])

        binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
        binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
        binding.CreateBlendShapesAttr(Vt.TokenArray(tokens))
        binding.CreateBlendShapeTargetsRel().SetTargets(shape_paths)
        binding.CreateJointIndicesPrimvar(constant=True, elementSize=1).Set(Vt.IntArray([0]))
        binding.CreateJointWeightsPrimvar(constant=True, elementSize=1).Set(Vt.FloatArray([1.0]))
        binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))

        if texture is not None:
            write_png(path.parent / texture, rig.neutral_texture)
            _bind_preview_material(stage, mesh, texture)
        stage.GetRootLayer().Save()
        del stage


def _bind_preview_material(stage, mesh, texture: str) -> None:
    from pxr import Sdf, UsdShade  # heavy: usd-core, only when writing USD

    material = UsdShade.Material.Define(stage, "/Rig/Materials/neutral")
    surface = UsdShade.Shader.Define(stage, material.GetPath().AppendChild("Surface"))
    surface.CreateIdAttr("UsdPreviewSurface")
    surface.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(1.0)
    surface.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(0.0)
    reader = UsdShade.Shader.Define(stage, material.GetPath().AppendChild("StReader"))
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
    image = UsdShade.Shader.Define(stage, material.GetPath().AppendChild("Texture"))
    image.CreateIdAttr("UsdUVTexture")
    image.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(f"./{texture}"))
    image.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("sRGB")
    image.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(
        reader.ConnectableAPI(), "result")
    image.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
    surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(
        image.ConnectableAPI(), "rgb")
    material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)


def write_usdz(path: str | Path, rig: Rig, *, masked: bool = False, names: str = "scan") -> None:
    """Write ``rig`` as a USDZ package (``rig.usdc`` + ``textures/*.png``), atomically.

    The stage is :func:`write_usd`'s, with every expression texture, written into
    a temporary folder and packaged by OpenUSD's own
    ``UsdUtils.CreateNewUsdzPackage`` (which follows the stage's asset paths:
    the material's neutral texture and each BlendShape's ``scanrig:texture``).

    Raises
    ------
    ValueError
        If ``path`` does not end in ``.usdz``.
    RuntimeError
        If OpenUSD fails to write the package.
    """
    import tempfile

    from pxr import UsdUtils  # heavy: usd-core, only when writing USD

    path = Path(path)
    if path.suffix != ".usdz":
        raise ValueError(f"{path}: a USDZ package must end in .usdz")
    with tempfile.TemporaryDirectory(prefix="scanrig-usdz-") as tmp:
        root = Path(tmp) / "rig.usdc"
        write_usd(root, rig, masked=masked, names=names, expression_textures=True)
        with atomic_path(path) as out:
            if not UsdUtils.CreateNewUsdzPackage(str(root), str(out)):
                raise RuntimeError(f"{path}: OpenUSD could not write the USDZ package")


def validate_usd(path: str | Path) -> list[str]:
    """Errors OpenUSD's validators (``pxr.UsdValidation``, every registered one) find in a
    USD file or USDZ package; an empty list when it passes.

    Warnings are not errors and are left out.
    """
    from pxr import Usd, UsdValidation  # heavy: usd-core, only when validating USD

    stage = Usd.Stage.Open(str(path))
    if stage is None:
        return [f"{path}: OpenUSD cannot open it"]
    ctx = UsdValidation.ValidationContext(UsdValidation.ValidationRegistry().GetOrLoadAllValidators())
    errors = ctx.Validate(stage)
    return [e.GetMessage() for e in errors if e.GetType() == UsdValidation.ValidationErrorType.Error]
