"""Stage 6, the artist mesh: the rig's topology and UVs on the neutral's maps.

* :mod:`.artist`: :class:`ArtistMesh`, :func:`make_artist_mesh` (decimated from the
  neutral's maps), :func:`load_artist_mesh` (the user's own OBJ, projected onto the maps);
* :mod:`.grid`: grid triangulation, decimation, clean-up of the generated mesh;
* :mod:`.holes`: the neutral's small holes spanned by a membrane (:func:`fill_neutral_holes`).
"""

from .artist import ArtistMesh, face_region, load_artist_mesh, make_artist_mesh, map_uv
from .holes import fill_neutral_holes

__all__ = [
    "ArtistMesh", "face_region", "fill_neutral_holes", "load_artist_mesh", "make_artist_mesh", "map_uv",
]
