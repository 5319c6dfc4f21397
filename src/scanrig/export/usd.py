"""USD export: ``rig.usda`` / ``rig.usdc``, a UsdSkel blend-shape rig.

A ``SkelRoot`` ``/Rig`` holding the ``Mesh`` ``/Rig/Face`` (``st`` primvar =
the OBJ-convention UVs, since USD's ``st`` runs bottom-up too; vertex
normals), one ``BlendShape`` per expression under the mesh (``offsets`` and
``normalOffsets`` in rig units), bound through ``SkelBindingAPI``, a
one-joint ``Skeleton`` ``/Rig/Skel`` and a ``SkelAnimation`` ``/Rig/Anim``
with ``blendShapes`` and zero ``blendShapeWeights``; ``metersPerUnit =
mm_per_unit / 1000``, ``upAxis = Y``.  A ``UsdPreviewSurface`` material reads
``textures/neutral.png`` (relative to the USD file, as written by
:func:`write_shapes` into the same folder); each BlendShape's
``customData["scanrig:texture"]`` names its expression texture.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .._version import __version__
from ..core import atomic_path, write_png
from ..rig import Rig
from .prepare import check_rig, export_normals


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


def write_usd(path: str | Path, rig: Rig, *, texture: str | None = "textures/neutral.png") -> None:
    """Write ``rig`` as a UsdSkel blend-shape rig (``.usda`` or ``.usdc``), atomically.

    Parameters
    ----------
    texture : str or None
        Path of the neutral texture relative to the USD file; the PNG is
        (re)written there too (the same file :func:`write_shapes` writes), so
        the stage's asset references always resolve.  ``None``: no material.
    """
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt  # heavy: usd-core, only when writing USD

    check_rig(rig)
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
        for i, name in enumerate(rig.names):
            prim_path = mesh.GetPath().AppendChild(_usd_name(name, used))
            bs = UsdSkel.BlendShape.Define(stage, prim_path)
            shape = np.asarray(rig.shapes[i], dtype=np.float32)
            bs.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy((shape.astype(np.float64) - neutral).astype(np.float32)))
            bs.CreateNormalOffsetsAttr(Vt.Vec3fArray.FromNumpy(export_normals(shape, faces) - n0))
            bs.GetPrim().SetCustomDataByKey("scanrig:name", name)
            bs.GetPrim().SetCustomDataByKey("scanrig:texture", f"textures/{name}.png")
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
