"""The indoor family: a room with windows onto a sunlit outside, ceiling lights, furniture, shelves, pictures."""

from __future__ import annotations

import numpy as np

from renderers.procedural import textures as tx
from renderers.procedural.geometry import Material
from renderers.procedural.kit import Kit

__all__ = ["build_room"]

_BOOK_COLORS = ((0.55, 0.1, 0.08), (0.1, 0.2, 0.45), (0.15, 0.35, 0.2), (0.8, 0.7, 0.5), (0.12, 0.12, 0.12),
                (0.85, 0.85, 0.8), (0.6, 0.4, 0.15), (0.45, 0.2, 0.4), (0.85, 0.5, 0.15), (0.3, 0.5, 0.6))


def build_room(kit: Kit) -> dict:
    """Fill ``kit.world`` with a furnished room (G frame, floor at Y = 0); returns the drawn parameters."""
    rng, w = kit.rng, kit.world
    W, D, Hc = float(rng.uniform(3.5, 9.0)), float(rng.uniform(4.0, 11.0)), float(rng.uniform(2.5, 3.6))
    cam_h = float(min(rng.uniform(1.2, 1.8), Hc - 0.6))
    cx = float(rng.uniform(-W / 2 + 1.0, W / 2 - 1.0))
    cz = float(rng.uniform(-D / 2 + 1.0, D / 2 - 1.0))
    w.camera = (cx, cam_h, cz)
    w.yaw = float(rng.uniform(-np.pi, np.pi))
    p: dict = {"width_m": W, "depth_m": D, "ceiling_m": Hc, "camera_height_m": cam_h, "camera_xz_m": [cx, cz],
               "yaw_rad": w.yaw}
    sky = kit.sky((15.0, 60.0))
    # exposure balance: an interior is ~100x darker than daylight; dimming the outside instead keeps the
    # windows a few times brighter than the room (still HDR) without a black interior under y_white
    outside = float(rng.uniform(0.04, 0.2))
    sky["sun_scale"] = sky["sky_scale"] = outside
    cam = np.array(w.camera)

    # outside: ground, a few trees and buildings
    out_ground = kit.textured("out_ground", tx.grass, 3.0, color=kit.vary((0.35, 0.45, 0.2), 0.2))
    out_ground.quad([-1500, -0.3, 1500], [3000, 0, 0], [0, 0, -3000], tile=3.0)
    styles = [kit.building_style(k) for k in range(2)]
    for _ in range(int(rng.integers(3, 12))):
        a = rng.uniform(0, 2 * np.pi)
        r = rng.uniform(18, 70)
        c = np.array([np.cos(a) * r, -0.3, np.sin(a) * r])
        kit.building(styles[int(rng.integers(0, 2))], c, float(rng.uniform(10, 30)), 15.0,
                     float(rng.uniform(6, 30)), yaw=float(np.arctan2(c[0], c[2])))
    for _ in range(int(rng.integers(2, 10))):
        a = rng.uniform(0, 2 * np.pi)
        r = rng.uniform(max(W, D) / 2 + 3, 30)
        h = float(rng.uniform(4, 12))
        kit.tree(np.array([np.cos(a) * r, -0.3, np.sin(a) * r]), h, h * 0.3, "round")

    # surfaces
    floor_kind = str(rng.choice(["wood", "wood", "tiles", "carpet"]))
    if floor_kind == "wood":
        floor = kit.textured("floor", tx.wood_planks, 2.0, color=kit.vary((0.62, 0.45, 0.3), 0.2), planks=10)
    elif floor_kind == "tiles":
        n = int(rng.choice([4, 5, 8]))
        floor = kit.textured("floor", tx.paving, 2.0, kind="glossy", alpha=0.15, rows=n, cols=n,
                             color=kit.vary((0.8, 0.78, 0.72), 0.25), grout=(0.5, 0.5, 0.48), variation=0.04)
    else:
        floor = kit.textured("floor", tx.fabric, 1.0, color=kit.vary((0.45, 0.42, 0.38), 0.3))
    floor.quad([-W / 2, 0, D / 2], [W, 0, 0], [0, 0, -D], tile=2.0 if floor_kind != "carpet" else 1.0)
    wall_c = kit.vary(((0.9, 0.88, 0.84), (0.85, 0.82, 0.72), (0.75, 0.8, 0.82), (0.82, 0.75, 0.7),
                       (0.7, 0.76, 0.68), (0.95, 0.95, 0.95))[int(rng.integers(0, 6))], 0.05)
    wallm = kit.textured("walls", tx.plaster, 2.0, color=wall_c, rough=0.08, stains=0.05)
    accent = int(rng.integers(-1, 4))
    if accent >= 0:
        accent_kind = rng.random()
        if accent_kind < 0.5:
            accm = kit.textured("accent", tx.bricks, 2.0, color=kit.vary((0.6, 0.35, 0.28), 0.15),
                                rows=0, cols=0, mortar=(0.7, 0.7, 0.7), variation=0.1, photo=True)
        else:
            accm = kit.textured("accent", tx.fabric, 1.0, color=kit.vary((0.5, 0.6, 0.65), 0.3),
                                stripes=int(rng.integers(6, 20)))
    ceil = kit.textured("ceiling", tx.plaster, 2.0, color=(0.93, 0.93, 0.92), rough=0.05, stains=0.02)
    ceil.quad([-W / 2, Hc, -D / 2], [W, 0, 0], [0, 0, D], tile=2.0)
    frame = kit.solid("window_frame", kit.vary(((0.95, 0.95, 0.95), (0.3, 0.22, 0.15), (0.2, 0.2, 0.2))[
        int(rng.integers(0, 3))], 0.03))
    skirting = kit.solid("skirting", kit.vary((0.9, 0.9, 0.88), 0.1))
    t = 0.22  # wall thickness (window reveals)
    walls = [  # origin corner, along-wall unit vector, length, inward normal
        (np.array([-W / 2, 0, -D / 2]), np.array([1.0, 0, 0]), W, np.array([0, 0, 1.0])),
        (np.array([W / 2, 0, -D / 2]), np.array([0, 0, 1.0]), D, np.array([-1.0, 0, 0])),
        (np.array([W / 2, 0, D / 2]), np.array([-1.0, 0, 0]), W, np.array([0, 0, -1.0])),
        (np.array([-W / 2, 0, D / 2]), np.array([0, 0, -1.0]), D, np.array([1.0, 0, 0])),
    ]
    n_windows = 0
    window_walls = [i for i in range(4) if rng.random() < 0.55] or [int(rng.integers(0, 4))]
    door_wall = int(rng.integers(0, 4))
    openings: dict[int, list[tuple[float, float, float, float]]] = {i: [] for i in range(4)}
    up = np.array([0, 1.0, 0])
    for i, (o, e, L, n) in enumerate(walls):
        holes: list[tuple[float, float]] = []
        y0 = y1 = 0.0
        if i in window_walls:
            nw = int(rng.integers(1, max(2, int(L / 2.2)) + 1))
            ww = float(min(rng.uniform(0.8, 2.2), L / nw - 0.5))
            y0 = float(rng.uniform(0.3, 1.0))
            y1 = float(min(Hc - 0.25, y0 + rng.uniform(1.1, 2.2)))
            for k in range(nw):
                sc = (k + 0.5) * L / nw
                holes.append((sc - ww / 2, sc + ww / 2))
                openings[i].append((sc - ww / 2, sc + ww / 2, y0, y1))
            n_windows += nw
        mesh = accm if i == accent else wallm
        s = 0.0
        for a, b in holes:
            mesh.quad(o + e * s, e * (a - s), up * Hc, uv0=(s / 2, 0), uv1=(a / 2, Hc / 2))
            mesh.quad(o + e * a, e * (b - a), up * y0, uv0=(a / 2, 0), uv1=(b / 2, y0 / 2))
            mesh.quad(o + e * a + up * y1, e * (b - a), up * (Hc - y1), uv0=(a / 2, y1 / 2), uv1=(b / 2, Hc / 2))
            # reveals and frame
            mesh.quad(o + e * a + up * y0, -n * t, up * (y1 - y0), tile=2.0)
            mesh.quad(o + e * b + up * y0, -n * t, up * (y1 - y0), tile=2.0)
            mesh.quad(o + e * a + up * y1, -n * t, e * (b - a), tile=2.0)
            frame.box(o + e * (a + b) / 2 + up * (y0 - 0.04) + n * 0.02, (b - a + 0.1, 0.05, 0.3),
                      yaw=float(np.arctan2(n[0], n[2])), bottom=True)
            mid = o + e * (a + b) / 2 - n * t * 0.6
            yaw_w = float(np.arctan2(e[0], e[2]))
            frame.box(mid + up * y0, (0.06, y1 - y0, 0.06), yaw=yaw_w)
            if y1 - y0 > 1.4:
                frame.box(mid + up * (y0 + (y1 - y0) * 0.62), (0.06, 0.06, b - a), yaw=yaw_w)
            for ss in (a, b):
                frame.box(o + e * ss - n * t * 0.6 + up * y0, (0.07, y1 - y0, 0.07), yaw=yaw_w)
            frame.box(o + e * (a + b) / 2 - n * t * 0.6 + up * (y1 - 0.07), (0.07, 0.07, b - a), yaw=yaw_w)
            s = b
        mesh.quad(o + e * s, e * (L - s), up * Hc, uv0=(s / 2, 0), uv1=(L / 2, Hc / 2))
        skirting.box(o + e * L / 2 + n * 0.01, (0.02, 0.1, L), yaw=float(np.arctan2(e[0], e[2])))

    footprints: list[tuple[float, float, float, float]] = []

    def free(x: float, z: float, hw: float, hd: float) -> bool:
        if x - hw < -W / 2 or x + hw > W / 2 or z - hd < -D / 2 or z + hd > D / 2:
            return False
        if abs(x - cam[0]) < hw + 0.7 and abs(z - cam[2]) < hd + 0.7:
            return False
        return all(abs(x - fx) >= hw + fw or abs(z - fz) >= hd + fd for fx, fz, fw, fd in footprints)

    def against_wall(width: float, depth: float) -> tuple[np.ndarray, float, int, float] | None:
        for _ in range(30):
            i = int(rng.integers(0, 4))
            o, e, L, n = walls[i]
            if L < width + 0.2:
                continue
            s = float(rng.uniform(width / 2 + 0.05, L - width / 2 - 0.05))
            c = o + e * s + n * (depth / 2 + 0.02)
            hw = abs(e[0]) * width / 2 + abs(n[0]) * depth / 2
            hd = abs(e[2]) * width / 2 + abs(n[2]) * depth / 2
            if free(c[0], c[2], hw, hd):
                footprints.append((c[0], c[2], hw, hd))
                return c, float(np.arctan2(n[0], n[2])), i, s
        return None

    # door
    door_w = 0.9
    res = against_wall(door_w + 0.3, 0.9)
    wood_c = kit.vary(((0.55, 0.38, 0.25), (0.85, 0.85, 0.82), (0.35, 0.25, 0.18))[int(rng.integers(0, 3))], 0.1)
    door = kit.textured("door", tx.wood_planks, 1.0, color=wood_c, planks=2)
    if res is not None:
        c, yaw, i, s = res
        o, e, L, n = walls[i]
        base = o + e * s + n * 0.02
        door.box(base, (door_w, 2.05, 0.04), yaw=yaw)
        frame.box(base, (door_w + 0.16, 2.12, 0.02), yaw=yaw)
        kit.solid("chrome", (0.8, 0.8, 0.8), "metal", 0.15).box(base + e * 0.35 + up * 1.0 + n * 0.05,
                                                                  (0.12, 0.03, 0.06), yaw=yaw)
    # ceiling lights
    n_lights = int(rng.integers(1, 6))
    warm = rng.uniform(0, 1)
    rad = float(rng.uniform(2.0, 5.0) * 4.0 / max(n_lights, 1) ** 0.5)
    light_rgb = (rad, rad * (0.95 - 0.15 * warm), rad * (0.9 - 0.35 * warm))
    lamp = kit.mat("ceiling_light", Material("emitter", radiance=light_rgb))
    housing = kit.solid("housing", (0.9, 0.9, 0.9))
    for k in range(n_lights):
        lx = float(rng.uniform(-W / 2 + 0.8, W / 2 - 0.8))
        lz = float(rng.uniform(-D / 2 + 0.8, D / 2 - 0.8))
        if abs(lx - cam[0]) < 1.0 and abs(lz - cam[2]) < 1.0:
            lx = float(np.clip(cam[0] + np.sign(lx - cam[0] or 1.0) * 1.2, -W / 2 + 0.4, W / 2 - 0.4))
        sx, sz = (float(v) for v in rng.uniform(0.25, 0.7, 2))
        if rng.random() < 0.5:
            housing.box([lx, Hc - 0.06, lz], (sx + 0.06, 0.06, sz + 0.06))
            lamp.quad([lx - sx / 2, Hc - 0.065, lz - sz / 2], [sx, 0, 0], [0, 0, sz])
        else:  # pendant: a cord and a shade with the light under it
            drop = float(rng.uniform(0.5, 1.0))
            housing.cylinder([lx, Hc - drop, lz], drop, 0.005, segments=6)
            shade = kit.solid("shade", kit.vary((0.2, 0.2, 0.2), 0.5))
            r = float(rng.uniform(0.15, 0.35))
            shade.cylinder([lx, Hc - drop - 0.25, lz], 0.27, (r, 0.06), segments=20, cap=True)
            lamp.quad([lx - r * 0.6, Hc - drop - 0.2, lz - r * 0.6], [r * 1.2, 0, 0], [0, 0, r * 1.2])
    # rug
    if rng.random() < 0.6:
        rug = kit.textured("rug", tx.fabric, 1.0, color=kit.vary((0.55, 0.25, 0.2), 0.4),
                           stripes=int(rng.integers(0, 12)))
        rw_, rd_ = float(rng.uniform(1.5, min(3.5, W - 1))), float(rng.uniform(1.5, min(4.0, D - 1)))
        rug.box([float(rng.uniform(-0.5, 0.5)), 0, float(rng.uniform(-0.5, 0.5))], (rw_, 0.012, rd_), tile=1.0)
    # table and chairs
    furn = kit.textured("furniture_wood", tx.wood_planks, 1.0, color=wood_c, planks=3)
    fabric = kit.textured("upholstery", tx.fabric, 0.5, color=kit.vary((0.3, 0.35, 0.45), 0.5))
    metal = kit.solid("furniture_metal", (0.15, 0.15, 0.15), "metal", 0.3)
    n_tables = 0
    if rng.random() < 0.75:
        tw, td = float(rng.uniform(0.8, 2.0)), float(rng.uniform(0.7, 1.1))
        for _ in range(20):
            x, z = float(rng.uniform(-W / 2, W / 2)), float(rng.uniform(-D / 2, D / 2))
            if free(x, z, tw / 2 + 0.6, td / 2 + 0.6):
                footprints.append((x, z, tw / 2 + 0.6, td / 2 + 0.6))
                c = np.array([x, 0, z])
                furn.box(c + [0, 0.72, 0], (tw, 0.04, td), bottom=True)
                for sx in (-1, 1):
                    for sz in (-1, 1):
                        furn.box(c + [sx * (tw / 2 - 0.06), 0, sz * (td / 2 - 0.06)], (0.05, 0.72, 0.05))
                for k in range(int(rng.integers(0, 5))):
                    sz = 1 if k % 2 else -1
                    cx_ = (k // 2 - 0.5) * tw * 0.5 if tw > 1.2 else 0.0
                    cc = c + [cx_, 0, sz * (td / 2 + 0.25)]
                    furn.box(cc + [0, 0.43, 0], (0.42, 0.04, 0.42), bottom=True)
                    furn.box(cc + [0, 0.43, sz * 0.2], (0.42, 0.45, 0.03))
                    for lx in (-0.18, 0.18):
                        for lz in (-0.18, 0.18):
                            metal.box(cc + [lx, 0, lz], (0.025, 0.43, 0.025))
                n_tables += 1
                break
    # sofa
    if rng.random() < 0.6:
        sw = float(rng.uniform(1.6, 2.6))
        res = against_wall(sw, 0.9)
        if res is not None:
            c, yaw, _, _ = res
            R = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
            fabric.box(c + [0, 0.08, 0], (sw, 0.35, 0.85), yaw=yaw, bottom=True)
            fabric.box(c + R @ [0, 0.43, -0.32], (sw, 0.45, 0.2), yaw=yaw)
            for sx in (-1, 1):
                fabric.box(c + R @ [sx * (sw / 2 - 0.1), 0.43, 0], (0.2, 0.22, 0.85), yaw=yaw)
            metal.box(c, (sw - 0.1, 0.08, 0.75), yaw=yaw)
    # shelves with books
    n_shelves = int(rng.integers(0, 4))
    books = 0
    shelf_m = kit.textured("shelf_wood", tx.wood_planks, 1.0, color=kit.vary(wood_c, 0.1), planks=2)
    for _ in range(n_shelves):
        sw, sh = float(rng.uniform(0.8, 1.8)), float(rng.uniform(1.2, min(2.4, Hc - 0.2)))
        res = against_wall(sw, 0.35)
        if res is None:
            continue
        c, yaw, _, _ = res
        R = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
        shelf_m.box(c + R @ [0, 0, -0.16], (sw, sh, 0.02), yaw=yaw)
        for sx in (-1, 1):
            shelf_m.box(c + R @ [sx * sw / 2, 0, 0], (0.03, sh, 0.34), yaw=yaw)
        levels = max(2, int(sh / 0.38))
        for lv in range(levels + 1):
            y = lv * sh / levels
            shelf_m.box(c + [0, y, 0], (sw, 0.025, 0.34), yaw=yaw, bottom=True)
            if lv == levels:
                break
            x = -sw / 2 + 0.04
            while x < sw / 2 - 0.06:
                bw = float(rng.uniform(0.02, 0.06))
                if rng.random() < 0.15:
                    x += float(rng.uniform(0.05, 0.2))
                    continue
                bh = float(rng.uniform(0.18, min(0.34, sh / levels - 0.04)))
                col = _BOOK_COLORS[int(rng.integers(0, len(_BOOK_COLORS)))]
                kit.solid(f"book{col}", col, "glossy", 0.3).box(
                    c + R @ [x + bw / 2, y + 0.025, -0.02], (bw, bh, float(rng.uniform(0.16, 0.24))), yaw=yaw)
                books += 1
                x += bw + 0.003
    # cabinets / sideboards / desk
    for _ in range(int(rng.integers(0, 4))):
        cw, ch, cd = float(rng.uniform(0.6, 1.8)), float(rng.uniform(0.5, 1.1)), float(rng.uniform(0.4, 0.6))
        res = against_wall(cw, cd)
        if res is None:
            continue
        c, yaw, _, _ = res
        R = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
        body = kit.solid(f"cabinet{int(rng.integers(0, 3))}",
                         kit.vary(((0.9, 0.9, 0.88), (0.2, 0.2, 0.22), wood_c)[int(rng.integers(0, 3))], 0.05),
                         "glossy", 0.25)
        body.box(c + [0, 0.05, 0], (cw, ch, cd), yaw=yaw)
        metal.box(c, (cw - 0.05, 0.05, cd - 0.05), yaw=yaw)
        nd = max(1, int(cw / 0.45))
        for k in range(nd):
            metal.box(c + R @ [(-cw / 2 + (k + 0.5) * cw / nd), 0.05 + ch * 0.8, cd / 2 + 0.01],
                      (0.1, 0.015, 0.02), yaw=yaw)
        if rng.random() < 0.5:  # a vase or a lamp on top
            kit.solid("vase", kit.vary((0.7, 0.3, 0.2), 0.5), "glossy", 0.05).cylinder(
                c + [0, 0.05 + ch, 0], 0.3, (0.08, 0.05), segments=14)
    # plants
    pot = kit.solid("pot", kit.vary((0.6, 0.35, 0.25), 0.2))
    for _ in range(int(rng.integers(0, 4))):
        res = against_wall(0.5, 0.5)
        if res is None:
            continue
        c, _, _, _ = res
        pot.cylinder(c, 0.4, (0.16, 0.22), segments=16)
        hp = float(rng.uniform(0.5, 1.4))
        for _ in range(int(rng.integers(3, 7))):
            kit.foliage(int(rng.integers(0, 4))).blob(c + [rng.normal(0, 0.1), 0.4 + hp * rng.uniform(0.3, 1.0),
                                                          rng.normal(0, 0.1)], (0.25, 0.3, 0.25), rng, subdiv=1,
                                                     bumps=0.35)
    # pictures on the walls (skimage photographs), upright and facing in
    n_pics = 0
    for _ in range(int(rng.integers(0, 6))):
        i = int(rng.integers(0, 4))
        o, e, L, n = walls[i]
        pw, ph = float(rng.uniform(0.4, 1.2)), float(rng.uniform(0.35, 0.9))
        if L < pw + 0.4:
            continue
        s = float(rng.uniform(pw / 2 + 0.2, L - pw / 2 - 0.2))
        yc = float(rng.uniform(1.3, min(Hc - ph / 2 - 0.15, 1.9)))
        if any(a - pw / 2 - 0.1 < s < b + pw / 2 + 0.1 for a, b, _, _ in openings[i]):
            continue
        name = tx.PICTURES[int(rng.integers(0, len(tx.PICTURES)))]
        res_px = max(8, int(min(512, kit.px_per_m * 4)))
        img = tx.skimage_rgb(name, (res_px, max(8, int(res_px * pw / ph))))
        if img is None:
            continue
        key = f"picture{n_pics}"
        kit.mat(key, Material("diffuse", texture=np.ascontiguousarray(img[::-1])))
        # eu points to the viewer's right when facing the wall from inside: e x up ... = -(n) side check
        right = np.cross(up, n)  # for an observer looking along -n (at the wall), right = up x n
        c = o + e * s + n * 0.035
        kit.world.meshes[key].quad(c - right * pw / 2 + up * (yc - ph / 2), right * pw, up * ph, uv0=(0, 0),
                                   uv1=(1, 1))
        frame_c = kit.solid("picture_frame", kit.vary((0.15, 0.12, 0.1), 0.3))
        frame_c.box(c - n * 0.02 + up * (yc - ph / 2 - 0.04), (pw + 0.08, ph + 0.08, 0.03),
                    yaw=float(np.arctan2(n[0], n[2])))
        n_pics += 1
    p.update(outside_scale=outside, floor=floor_kind, windows=n_windows, window_walls=window_walls, door_wall=door_wall,
             lights=n_lights, light_radiance=light_rgb, tables=n_tables, shelves=n_shelves, books=books,
             pictures=n_pics, accent_wall=accent)
    return p
