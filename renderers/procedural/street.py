"""The street family: a road with markings, raised pavements, facades on both sides, trees, lamps, cars."""

from __future__ import annotations

import numpy as np

from renderers.procedural import textures as tx
from renderers.procedural.kit import Kit

__all__ = ["build_street"]


def build_street(kit: Kit) -> dict:
    """Fill ``kit.world`` with a street (G frame, street along Z); returns the drawn parameters."""
    rng, w = kit.rng, kit.world
    lanes = int(rng.choice([1, 2, 2, 3, 4]))
    road_w = float(lanes * rng.uniform(3.0, 3.6) + (rng.uniform(0, 4.5) if rng.random() < 0.5 else 0.0))
    pave_w = float(rng.uniform(2.0, 5.0))
    kerb = float(rng.uniform(0.1, 0.16))
    half_len = float(rng.uniform(120, 220))
    setback = float(rng.uniform(0.0, 1.5))
    side_h = [float(rng.uniform(7, 28)), float(rng.uniform(7, 28))]
    p: dict = {"lanes": lanes, "road_width_m": road_w, "pavement_width_m": pave_w, "kerb_m": kerb,
               "half_length_m": half_len, "setback_m": setback, "side_heights_m": side_h}
    # camera: on a pavement or on the road
    on_road = rng.random() < 0.45
    side = float(rng.choice([-1.0, 1.0]))
    if on_road:
        cx = float(rng.uniform(-road_w / 2 + 1.0, road_w / 2 - 1.0))
        ground_y = 0.0
    else:
        cx = side * float(road_w / 2 + rng.uniform(0.6, max(0.7, pave_w - 0.6)))
        ground_y = kerb
    cam_h = float(rng.uniform(1.2, 1.8))
    w.camera = (cx, ground_y + cam_h, 0.0)
    w.yaw = float(rng.uniform(-np.pi, np.pi))
    p.update(camera_on_road=on_road, camera_x_m=cx, camera_height_m=cam_h, yaw_rad=w.yaw)
    kit.sky()

    # ground, road, pavements, kerbs
    ground = kit.textured("ground", tx.plaster, 6.0, color=kit.vary((0.45, 0.44, 0.4), hue=0.3), rough=0.4, stains=0.5)
    ground.quad([-1500, -0.03, 1500], [3000, 0, 0], [0, 0, -3000], tile=6.0)
    dash = float(rng.uniform(6.0, 12.0))
    road_tex = tx.asphalt_road(kit.tex_rng(), kit.tex_size(max(road_w, dash), hi=1024), lanes=lanes,
                               edge_lines=bool(rng.random() < 0.6), dash_frac=float(rng.uniform(0.3, 0.6)),
                               color=kit.vary((0.24, 0.24, 0.25), 0.15, hue=0.2),
                               marking=(0.9, 0.9, 0.85) if rng.random() < 0.8 else (0.9, 0.75, 0.2),
                               wear=float(rng.uniform(0.2, 0.5)))
    from renderers.procedural.geometry import Material

    road = kit.mat("road", Material("diffuse", texture=road_tex))
    road.quad([-road_w / 2, 0.0, half_len], [road_w, 0, 0], [0, 0, -2 * half_len], uv0=(0, 0),
              uv1=(1.0, 2 * half_len / dash))
    slab = float(rng.choice([0.3, 0.5, 0.6, 1.0]))
    pave = kit.textured("pavement", tx.paving, 3.0, rows=int(round(3.0 / slab)),
                        cols=int(round(3.0 / slab / rng.choice([1, 2]))),
                        color=kit.vary((0.62, 0.6, 0.56), 0.15, hue=0.3), grout=(0.45, 0.44, 0.42), variation=0.06,
                        offset=float(rng.choice([0.0, 0.5])))
    kerbm = kit.solid("kerb", kit.vary((0.62, 0.62, 0.6)))
    x_front = road_w / 2 + pave_w + setback
    for s in (-1, 1):
        x_in = s * road_w / 2
        pave.box([s * (road_w / 2 + 0.15 + (x_front - road_w / 2 - 0.15) / 2), 0, 0],
                 (x_front - road_w / 2 - 0.15 + 0.5, kerb, 2 * half_len), tile=3.0)
        kerbm.box([x_in + s * 0.075, 0, 0], (0.15, kerb + 0.005, 2 * half_len), tile=1.0)

    # zebra crossing
    if rng.random() < 0.5:
        zc = float(rng.uniform(-30, 30))
        paint = kit.solid("zebra", (0.88, 0.88, 0.84))
        n = int(road_w / 1.0)
        for i in range(n):
            x = -road_w / 2 + 0.5 + i * road_w / n
            paint.box([x, 0, zc], (0.5, 0.006, 3.0))

    # buildings along both sides
    styles = [kit.building_style(k) for k in range(int(rng.integers(4, 8)))]
    n_build = 0
    for s in (-1, 1):
        z = -half_len
        while z < half_len:
            bw = float(rng.uniform(6, 24))
            if rng.random() < 0.1:
                z += float(rng.uniform(2.5, 8))  # alley
                continue
            st = styles[int(rng.integers(0, len(styles)))]
            floors = max(1, int(round(side_h[(s + 1) // 2] * rng.uniform(0.6, 1.5) / st["floor_h"])))
            bh = floors * st["floor_h"] + float(rng.uniform(0.3, 1.2))
            depth = float(rng.uniform(10, 22))
            xf = s * (x_front + (rng.uniform(0, 0.8) if rng.random() < 0.3 else 0.0))
            kit.building(st, np.array([xf, 0.0, z + bw / 2]), bw, depth, bh, yaw=float(s * np.pi / 2))
            n_build += 1
            z += bw
        # buildings across the far ends (closing the vista) or open
    for e in (-1, 1):
        if rng.random() < 0.5:
            st = styles[int(rng.integers(0, len(styles)))]
            bh = float(rng.uniform(10, 35))
            kit.building(st, np.array([float(rng.uniform(-5, 5)), 0.0, e * (half_len + 2)]),
                         float(2 * x_front + 30), 20.0, bh, yaw=np.pi if e < 0 else 0.0)
    # distant towers
    towers = int(rng.integers(0, 12))
    for _ in range(towers):
        st = styles[int(rng.integers(0, len(styles)))]
        ang = rng.uniform(0, 2 * np.pi)
        dist = rng.uniform(70, 300)
        c = np.array([np.cos(ang) * dist, 0.0, np.sin(ang) * dist])
        if abs(c[0]) < x_front + 25:
            c[0] = np.sign(c[0] or 1) * (x_front + 25 + rng.uniform(0, 40))
        kit.building(st, c, float(rng.uniform(15, 40)), float(rng.uniform(15, 40)), float(rng.uniform(30, 90)),
                     yaw=float(np.arctan2(c[0], c[2])))

    cam = np.array(w.camera)

    def clear(x: float, z: float, r: float) -> bool:
        return (x - cam[0]) ** 2 + (z - cam[2]) ** 2 > r * r

    # trees and lamps on the pavements
    n_trees = 0
    tree_kind = str(rng.choice(["round", "round", "conifer"]))
    for s in (-1, 1):
        if rng.random() < 0.7:
            spacing = float(rng.uniform(7, 14))
            z = -half_len + rng.uniform(0, spacing)
            x = s * (road_w / 2 + rng.uniform(0.8, max(0.9, pave_w * 0.45)))
            pit = kit.textured("tree_pit", tx.gravel, 1.0, color=(0.35, 0.3, 0.25))
            while z < half_len:
                if clear(x, z, 1.5):
                    h = float(rng.uniform(5, 11))
                    kit.tree(np.array([x, kerb, z]), h, float(h * rng.uniform(0.22, 0.35)), tree_kind)
                    pit.box([x, kerb, z], (1.0, 0.01, 1.0))
                    n_trees += 1
                z += spacing * rng.uniform(0.85, 1.15)
        spacing = float(rng.uniform(18, 32))
        z = -half_len + rng.uniform(0, spacing)
        style = int(rng.integers(0, 4))
        lamp_h = float(rng.uniform(5, 9))
        while z < half_len:
            x = s * (road_w / 2 + 0.45)
            if clear(x, z, 1.0):
                kit.street_lamp(np.array([x, kerb, z]), lamp_h, np.array([-s, 0.0, 0.0]), style)
            z += spacing
    # cars: parked along the kerbs and in the lanes
    n_cars = 0
    for s in (-1, 1):
        if road_w > lanes * 3.2 + 1.5 or rng.random() < 0.5:
            z = -half_len + 5
            while z < half_len - 5:
                if rng.random() < 0.65:
                    x = s * (road_w / 2 - 1.1)
                    if clear(x, z, 3.2):
                        kit.car(np.array([x, 0.0, z]), float(rng.choice([0.0, np.pi]) + rng.normal(0, 0.02)))
                        n_cars += 1
                z += float(rng.uniform(5.2, 7.5))
    for _ in range(int(rng.integers(0, 6))):
        lane = int(rng.integers(0, lanes))
        x = -road_w / 2 + (lane + 0.5) * road_w / lanes
        z = float(rng.uniform(-80, 80))
        if clear(x, z, 3.5):
            kit.car(np.array([x, 0.0, z]), 0.0 if x > 0 else np.pi)
            n_cars += 1
    # bollards, bins, signs
    street = kit.solid("street_furniture", kit.vary((0.18, 0.2, 0.2)), "metal", 0.4)
    for _ in range(int(rng.integers(3, 15))):
        s = float(rng.choice([-1.0, 1.0]))
        x = s * (road_w / 2 + rng.uniform(0.3, pave_w - 0.3))
        z = float(rng.uniform(-60, 60))
        if not clear(x, z, 1.0):
            continue
        kind = rng.random()
        if kind < 0.5:
            street.cylinder([x, kerb, z], 0.9, 0.07, segments=10)
        elif kind < 0.8:
            bin_ = kit.solid("bin", kit.vary((0.15, 0.3, 0.2)), "glossy", 0.3)
            bin_.cylinder([x, kerb, z], 0.9, (0.25, 0.28), segments=14)
        else:
            street.cylinder([x, kerb, z], 2.6, 0.035, segments=8)
            sign = kit.solid(f"sign{int(rng.integers(0, 3))}", ((0.8, 0.1, 0.1), (0.1, 0.25, 0.7),
                                                              (0.9, 0.9, 0.9))[int(rng.integers(0, 3))], "glossy")
            sign.box([x, kerb + 2.2, z], (0.04, 0.6, 0.6))
    p.update(buildings=n_build, styles=[{k: v for k, v in st.items() if k != "frame"} for st in styles],
             trees=n_trees, cars=n_cars, towers=towers, tree_kind=tree_kind)
    return p
