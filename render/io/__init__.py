"""Media I/O: meshes (.glb/.gltf incl. Draco, .obj, .ply), animated glTF, video, npz, glTF export."""

from .atomic import atomic_dir, atomic_path
from .export import load_npz, morph_targets, save_npz, write_morph_glb
from .gltf import GltfAsset, list_clips, load_animation
from .mesh import Mesh, MeshSequence, Normalization, load_mesh, vertex_normals
from .video import Frame, Video, VideoInfo, iter_frames, probe_video, read_video, write_video

__all__ = ["atomic_dir", "atomic_path", "load_npz", "morph_targets", "save_npz", "write_morph_glb", "GltfAsset",
           "list_clips", "load_animation", "Mesh", "MeshSequence", "Normalization", "load_mesh", "vertex_normals",
           "Frame", "Video", "VideoInfo", "iter_frames", "probe_video", "read_video", "write_video"]
