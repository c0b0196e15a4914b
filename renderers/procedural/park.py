"""The park / plaza family: paved square, lawns, gravel paths, trees, hedges, benches, fountain, city edge."""

from __future__ import annotations

import numpy as np

from renderers.procedural import textures as tx
from renderers.procedural.kit import Kit

__all__ = ["build_park"]


def build_park(kit: Kit) -> dict:
    """Fill ``kit.world`` with a park or plaza around the camera (G frame); returns the drawn parameters."""
    rng, w = kit.rng, kit.world
    plaza_r = float(rng.uniform(3.5, 14))
    round_plaza = bool(rng.random() < 0.5)
    cam_h = float(rng.uniform(1.2, 1.8))
    cam_off = rng.uniform(-0.5, 0.5, 2) * plaza_r
    w.camera = (float(cam_off[0]), 0.02 + cam_h, float(cam_off[1]))
    w.yaw = float(rng.uniform(-np.pi, np.pi))
    p: dict = {"plaza_radius_m": plaza_r, "round_plaza": round_plaza, "camera_height_m": cam_h,
               "camera_offset_m": cam_off.tolist(), "yaw_rad": w.yaw}
    kit.sky()
    cam = np.array(w.camera)

    def clear(x: float, z: float, r: float) -> bool:
        return (x - cam[0]) ** 2 + (z - cam[2]) ** 2 > r * r

    lawn = kit.textured("lawn", tx.grass, 3.0, color=kit.vary((0.32, 0.45, 0.18), 0.15))
    lawn.quad([-1500, 0.0, 1500], [3000, 0, 0], [0, 0, -3000], tile=3.0)
    slab = float(rng.choice([0.4, 0.6, 0.8, 1.2]))
    pave = kit.textured("plaza", tx.paving, 4.8, rows=int(round(4.8 / slab)), cols=int(round(4.8 / slab)),
                        color=kit.vary((0.68, 0.64, 0.58), 0.2, hue=0.4), grout=(0.5, 0.48, 0.45), variation=0.1,
                        offset=float(rng.choice([0.0, 0.5])))
    if round_plaza:
        pave.disk([0, 0.02, 0], plaza_r, segments=96, tile=4.8)
    else:
        pave.box([0, 0, 0], (2 * plaza_r, 0.02, 2 * plaza_r), tile=4.8)
    # paths radiating from the plaza
    path = kit.textured("path", tx.gravel, 2.0, color=kit.vary((0.7, 0.64, 0.52), 0.1))
    n_paths = int(rng.integers(2, 6))
    angles = np.sort(rng.uniform(0, 2 * np.pi, n_paths))
    for a in angles:
        width = float(rng.uniform(1.8, 4.0))
        length = float(rng.uniform(40, 120))
        d = np.array([np.cos(a), 0, np.sin(a)])
        n = np.array([-d[2], 0, d[0]])
        p0 = d * plaza_r * 0.9 - n * width / 2 + [0, 0.012, 0]
        path.quad(p0, d * length, n * width, tile=2.0)
    # fountain
    fountain = bool(rng.random() < 0.6)
    if fountain:
        stone = kit.textured("stone", tx.plaster, 2.0, color=kit.vary((0.75, 0.72, 0.65), 0.1), rough=0.5)
        water = kit.textured("water", tx.water, 4.0, kind="glossy", alpha=0.02)
        fa = rng.uniform(0, 2 * np.pi)
        fd = float(rng.uniform(4.5, max(5.0, plaza_r * 0.7)))
        fc = cam + [np.cos(fa) * fd, 0, np.sin(fa) * fd]
        fc[1] = 0.02
        fr = float(rng.uniform(1.5, 3.5))
        stone.cylinder(fc, 0.55, fr, segments=48, tile=2.0)
        water.disk(fc + [0, 0.45, 0], fr * 0.94, segments=48)
        stone.cylinder(fc + [0, 0.45, 0], 1.2, (0.3, 0.2), segments=16)
        stone.cylinder(fc + [0, 1.6, 0], 0.25, (0.25, fr * 0.35), segments=24)
        water.disk(fc + [0, 1.84, 0], fr * 0.33, segments=24)
        stone.cylinder(fc + [0, 1.85, 0], 0.7, (0.1, 0.06), segments=10)
        p["fountain_m"] = [float(fd), float(fr)]
    # statue or kiosk
    if rng.random() < 0.4:
        a = rng.uniform(0, 2 * np.pi)
        c = cam + np.array([np.cos(a), 0, np.sin(a)]) * rng.uniform(6, 15)
        ped = kit.textured("stone2", tx.plaster, 2.0, color=kit.vary((0.6, 0.6, 0.58), 0.1), rough=0.5)
        bronze = kit.solid("bronze", (0.35, 0.45, 0.38), "metal", 0.35)
        c[1] = 0.0
        ped.box(c, (1.4, 1.6, 1.4), tile=2.0)
        bronze.blob(c + [0, 2.4, 0], (0.45, 0.9, 0.4), rng, subdiv=2, bumps=0.3)
        bronze.blob(c + [0, 3.45, 0], (0.22, 0.25, 0.22), rng, subdiv=1, bumps=0.1)
    # trees and hedges
    n_trees = int(rng.integers(20, 80))
    conifer_frac = float(rng.uniform(0, 0.5))
    placed = 0
    for _ in range(n_trees * 3):
        if placed >= n_trees:
            break
        ang = rng.uniform(0, 2 * np.pi)
        dist = plaza_r + 1.0 + rng.exponential(9)
        x, z = np.cos(ang) * dist, np.sin(ang) * dist
        h = float(rng.uniform(4, 16))
        crown = h * rng.uniform(0.22, 0.35)
        if not clear(x, z, crown + 1.0):
            continue
        kit.tree(np.array([x, 0.0, z]), h, crown, "conifer" if rng.random() < conifer_frac else "round")
        placed += 1
    hedge = kit.foliage(5)
    n_hedges = int(rng.integers(0, 8))
    for _ in range(n_hedges):
        ang = rng.uniform(0, 2 * np.pi)
        dist = plaza_r + rng.uniform(0.8, 3.0)
        c = np.array([np.cos(ang) * dist, 0.0, np.sin(ang) * dist])
        L = float(rng.uniform(3, 10))
        hedge.box(c, (0.9, rng.uniform(0.6, 1.4), L), yaw=float(-ang), tile=2.0)
    # benches around the plaza edge, facing in
    n_bench = int(rng.integers(0, 8))
    for _ in range(n_bench):
        ang = rng.uniform(0, 2 * np.pi)
        c = np.array([np.cos(ang), 0, np.sin(ang)]) * (plaza_r - 1.0)
        c[1] = 0.02
        if clear(c[0], c[2], 1.5):
            kit.bench(c, float(np.arctan2(c[0], c[2])))
    # lamps
    n_lamps = int(rng.integers(2, 10))
    style = int(rng.integers(0, 4))
    for i in range(n_lamps):
        ang = 2 * np.pi * i / n_lamps + rng.normal(0, 0.1)
        c = np.array([np.cos(ang), 0, np.sin(ang)]) * (plaza_r + 0.3)
        if clear(c[0], c[2], 1.0):
            kit.street_lamp(c + [0, 0.02, 0], float(rng.uniform(3.5, 5.5)), -c / np.linalg.norm(c), style | 1)
    # city edge: buildings facing the park
    styles = [kit.building_style(k) for k in range(int(rng.integers(3, 6)))]
    ring_r = float(rng.uniform(55, 140))
    n_build = int(rng.integers(6, 30))
    gap = rng.uniform(0, 2 * np.pi)
    gap_w = rng.uniform(0, 2.5)
    built = 0
    for i in range(n_build):
        ang = 2 * np.pi * i / n_build
        if (ang - gap) % (2 * np.pi) < gap_w:
            continue
        st = styles[int(rng.integers(0, len(styles)))]
        r = ring_r * rng.uniform(0.85, 1.2)
        c = np.array([np.cos(ang) * r, 0.0, np.sin(ang) * r])
        width = float(2 * np.pi * r / n_build * rng.uniform(0.6, 1.0))
        floors = int(rng.integers(3, 14))
        kit.building(st, c, width, float(rng.uniform(12, 25)), floors * st["floor_h"] + 0.8,
                     yaw=float(np.arctan2(c[0], c[2])))
        built += 1
    p.update(trees=placed, conifer_fraction=conifer_frac, hedges=n_hedges, benches=n_bench, lamps=n_lamps,
             paths=n_paths, buildings=built, ring_radius_m=ring_r,
             styles=[{k: v for k, v in st.items() if k != "frame"} for st in styles])
    return p
