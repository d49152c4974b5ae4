"""Headless rendering for envs/mpe.py: filled circles rasterised straight onto a numpy canvas, so "rgb_array" needs
no window system or drawing library (training machines, video capture); matplotlib is imported for "human" only."""

from __future__ import annotations

import numpy as np

FRAME_SIZE = 500  # pixels, square
MIN_HALF_WIDTH = 1.25  # world units shown either side of the centre: the [-1, 1] arena with a margin

ARENA_EDGE = np.array([215, 215, 215], dtype=np.uint8)
AGENT = np.array([89, 89, 217], dtype=np.uint8)  # MPE's agent colour (0.35, 0.35, 0.85)
OUTLINE = np.array([0, 0, 0], dtype=np.uint8)
LANDMARK = np.array([64, 64, 64], dtype=np.uint8)  # MPE's landmark colour (0.25, 0.25, 0.25)
TARGET = np.array([235, 150, 150], dtype=np.uint8)


def draw_frame(
    positions: np.ndarray,
    agent_size: float,
    landmarks: np.ndarray,
    targets: np.ndarray | None = None,
    landmark_size: float = 0.02,
) -> np.ndarray:
    """One copy's scene as an (H, W, 3) uint8 image: agents (blue), landmarks (grey), target points (pink); the view
    is fixed on the arena and zooms out only when something leaves it, so consecutive frames compare."""
    entities = [positions, landmarks] + ([targets] if targets is not None else [])
    half_width = max(MIN_HALF_WIDTH, 1.05 * float(np.max(np.abs(np.concatenate(entities)))))
    scale = FRAME_SIZE / (2 * half_width)  # pixels per world unit
    canvas = np.full((FRAME_SIZE, FRAME_SIZE, 3), 255, dtype=np.uint8)  # white

    def to_pixels(point: np.ndarray) -> tuple[float, float]:
        # image rows grow downwards, world y upwards
        return (point[0] + half_width) * scale, (half_width - point[1]) * scale

    lo, hi = to_pixels(np.array([-1.0, 1.0])), to_pixels(np.array([1.0, -1.0]))
    _draw_box(canvas, lo, hi, ARENA_EDGE)
    if targets is not None:
        for point in targets:
            _draw_disc(canvas, to_pixels(point), max(0.015 * scale, 2.0), TARGET)
    for point in landmarks:
        _draw_disc(canvas, to_pixels(point), max(landmark_size * scale, 2.0), LANDMARK)
    for point in positions:
        _draw_disc(canvas, to_pixels(point), max(agent_size * scale, 3.0), AGENT, outline=OUTLINE)
    return canvas


def _draw_disc(canvas: np.ndarray, centre: tuple[float, float], radius: float, colour, outline=None) -> None:
    (cx, cy), size = centre, len(canvas)  # the canvas is square
    x0, x1 = max(int(np.floor(cx - radius)), 0), min(int(np.ceil(cx + radius)) + 1, size)
    y0, y1 = max(int(np.floor(cy - radius)), 0), min(int(np.ceil(cy + radius)) + 1, size)
    if x0 >= x1 or y0 >= y1:
        return
    yy, xx = np.ogrid[y0:y1, x0:x1]
    dist = np.sqrt((xx + 0.5 - cx) ** 2 + (yy + 0.5 - cy) ** 2)
    patch = canvas[y0:y1, x0:x1]
    patch[dist <= radius] = colour
    if outline is not None:
        patch[(dist <= radius) & (dist > radius - 1.5)] = outline


def _draw_box(canvas: np.ndarray, top_left: tuple[float, float], bottom_right: tuple[float, float], colour) -> None:
    (x0, y0), (x1, y1) = (np.clip(np.round(c).astype(int), 0, len(canvas) - 1) for c in (top_left, bottom_right))
    canvas[[y0, y1], x0 : x1 + 1] = colour
    canvas[y0 : y1 + 1, [x0, x1]] = colour


def check_human_display() -> None:
    """Fail at construction, not mid-episode, when matplotlib cannot open a window (e.g. a headless machine)."""
    try:
        import matplotlib
    except ImportError as error:
        raise RuntimeError("render_mode='human' needs matplotlib; install it or use render_mode='rgb_array'") from error
    backend = matplotlib.get_backend().lower()
    try:
        from matplotlib.backends import BackendFilter, backend_registry

        interactive = {name.lower() for name in backend_registry.list_builtin(BackendFilter.INTERACTIVE)}
    except ImportError:  # matplotlib < 3.9
        from matplotlib import rcsetup

        interactive = {name.lower() for name in rcsetup.interactive_bk}
    if backend not in interactive:
        raise RuntimeError(
            f"render_mode='human' needs an interactive matplotlib backend with a display; the backend is {backend!r} "
            "(no display?). Use render_mode='rgb_array' and save the frames instead."
        )


def show_frame(frame: np.ndarray, figure, fps: float):
    """Show `frame` in a matplotlib window (created on the first call); returns the figure to reuse."""
    import matplotlib.pyplot as plt

    if figure is None:
        plt.ion()
        figure, axes = plt.subplots(figsize=(5, 5))
        axes.set_axis_off()
        axes.imshow(frame)
    else:
        figure.axes[0].images[0].set_data(frame)
    plt.pause(1.0 / fps)
    return figure
