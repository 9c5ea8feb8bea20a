"""Pure tensor functions for the lighting conventions of SPEC §2 (no nn.Module state)."""

from model.lighting.frame import dir_to_elaz, elaz_to_dir, wrap_azimuth
from model.lighting.panorama import (
    DOME_H,
    PANO_H,
    PANO_W,
    dir_to_pixel,
    pano_directions,
    pixel_elaz,
    roll_azimuth,
    solid_angle,
)
from model.lighting.relight import relight_sphere, relight_sphere_image, sphere_normals
from model.lighting.sun import (
    NO_SUN,
    N_CELLS,
    SUN_COLS,
    SUN_ROWS,
    cell_to_elaz,
    cos_mask,
    elaz_to_cell,
    mean_sun_direction,
    mirror_sun_probs,
    refine_sun,
    splat_sun,
    splat_sun_subpixel,
    sun_mask,
    sun_splat,
)
from model.lighting.tonemap import H_MAX, MU, T_MAX, display_tonemap, inverse_tonemap, tonemap

__all__ = [
    "DOME_H", "PANO_H", "PANO_W", "NO_SUN", "N_CELLS", "SUN_COLS", "SUN_ROWS", "H_MAX", "MU", "T_MAX",
    "elaz_to_dir", "dir_to_elaz", "wrap_azimuth", "pixel_elaz", "pano_directions", "solid_angle",
    "dir_to_pixel", "roll_azimuth", "cell_to_elaz", "elaz_to_cell", "sun_mask", "cos_mask", "refine_sun",
    "mean_sun_direction", "mirror_sun_probs", "splat_sun", "sun_splat", "splat_sun_subpixel", "tonemap", "inverse_tonemap", "display_tonemap",
    "relight_sphere", "relight_sphere_image", "sphere_normals",
]
