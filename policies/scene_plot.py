"""Drawing scenes top-down with matplotlib (circles for spheres and vertical cylinders,
rectangles for boxes, bands for horizontal cylinders)."""
from __future__ import annotations

from matplotlib.patches import Circle, Rectangle


def draw_scene_top_down(ax, scene, index: int = 0, z_slice: float | None = None) -> None:
    """Draw obstacles of scene `index` in the x-y plane. With `z_slice`, spheres are
    drawn at their cross-section at that height."""
    b = index if scene.batch_size > 1 else 0
    for x, y, z, r in scene.spheres[b].tolist():
        if r <= 0:
            continue
        if z_slice is not None:
            dz = abs(z - z_slice)
            if dz >= r:
                continue
            r = (r * r - dz * dz) ** 0.5
        ax.add_patch(Circle((x, y), r, color="tab:orange", alpha=0.6, lw=0))
    for x, y, r in scene.cylinders[b].tolist():
        if r > 0:
            ax.add_patch(Circle((x, y), r, color="tab:brown", alpha=0.7, lw=0))
    for cx, cy, _cz, hx, hy, hz in scene.boxes[b].tolist():
        if min(hx, hy, hz) > 0:
            ax.add_patch(Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy, color="tab:blue", alpha=0.5, lw=0))
    for x, _z, r in scene.cylinders_h[b].tolist():
        if r > 0:
            ax.axvspan(x - r, x + r, color="tab:purple", alpha=0.15, lw=0)
