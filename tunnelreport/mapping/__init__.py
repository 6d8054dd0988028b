"""Onboard voxel map: block-sparse occupancy + inspection bookkeeping (pure core, numba kernels)."""

from tunnelreport.mapping.voxel_map import (
    IntegrationStats,
    MapParams,
    RaycastResult,
    SurfaceClass,
    UnknownPolicy,
    VoxelFields,
    VoxelMap,
    VoxelState,
    WallEstimate,
    WallParams,
    detect_walls,
    fov_ray_grid,
    from_arrays,
    integrate_cloud,
    integrate_depth,
    integrate_sensor_cloud,
    is_free_segment,
    maps_equal,
    mark_inspected,
    raycast,
    segments_free,
    states_at,
    to_arrays,
    voxel_centres,
    voxel_fields,
    voxel_index,
)

__all__ = [
    "IntegrationStats", "MapParams", "RaycastResult", "SurfaceClass", "UnknownPolicy", "VoxelFields", "VoxelMap",
    "VoxelState",
    "WallEstimate", "WallParams", "detect_walls", "fov_ray_grid", "from_arrays", "integrate_cloud", "integrate_depth",
    "integrate_sensor_cloud",
    "is_free_segment", "maps_equal", "mark_inspected", "raycast", "segments_free", "states_at", "to_arrays",
    "voxel_centres", "voxel_fields", "voxel_index",
]
