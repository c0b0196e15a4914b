"""Shared furniture of the procedural worlds: materials, buildings, trees, lamps, cars, benches.

A :class:`Kit` wraps a :class:`~renderers.procedural.geometry.World` with two random streams: ``rng``
draws the layout (identical at every resolution) and ``tex_rng()`` hands each texture its own child
generator (texture detail scales with resolution without changing the layout).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from renderers.procedural import textures as tx
from renderers.procedural.geometry import Material, MeshBuilder, World

__all__ = ["Kit", "WALL_COLORS", "CAR_COLORS"]

#: sRGB facade colours: brick reds, sandstone, render pastels, greys.
WALL_COLORS: tuple[tuple[float, float, float], ...] = (
    (0.62, 0.32, 0.24), (0.55, 0.27, 0.2), (0.72, 0.55, 0.4), (0.82, 0.76, 0.62), (0.86, 0.84, 0.78),
    (0.7, 0.7, 0.68), (0.5, 0.5, 0.5), (0.78, 0.6, 0.45), (0.85, 0.72, 0.55), (0.6, 0.66, 0.7),
    (0.9, 0.88, 0.82), (0.42, 0.4, 0.38), (0.75, 0.5, 0.35), (0.8, 0.8, 0.72),
)
#: sRGB car paints.
CAR_COLORS: tuple[tuple[float, float, float], ...] = (
    (0.85, 0.85, 0.85), (0.1, 0.1, 0.11), (0.55, 0.56, 0.58), (0.7, 0.1, 0.08), (0.1, 0.2, 0.45),
    (0.9, 0.9, 0.92), (0.25, 0.27, 0.3), (0.05, 0.3, 0.2), (0.8, 0.6, 0.1), (0.4, 0.05, 0.05),
    (0.3, 0.45, 0.65),
)


class Kit:
    """Builder helpers bound to one world."""

    def __init__(self, world: World, rng: np.random.Generator, tex_seed: np.random.SeedSequence,
                 px_per_m: float) -> None:
        self.world = world
        self.rng = rng
        self._tex_seed = tex_seed
        self.px_per_m = float(px_per_m)

    # ------------------------------------------------------------------ materials
    def tex_rng(self) -> np.random.Generator:
        """A fresh generator for one texture (independent of the layout stream)."""
        return np.random.default_rng(self._tex_seed.spawn(1)[0])

    def tex_size(self, metres: float, lo: int = 16, hi: int = 1024) -> int:
        """Texture side (power of two) for a tile of ``metres`` at the kit's texel density."""
        n = max(lo, min(hi, int(metres * self.px_per_m)))
        return 1 << int(np.ceil(np.log2(max(n, 2))))

    def mat(self, name: str, mat: Material) -> MeshBuilder:
        """Register a material (once) and return its mesh builder."""
        return self.world.material(name, mat)

    def solid(self, name: str, rgb: tuple[float, float, float], kind: str = "diffuse",
              alpha: float = 0.2) -> MeshBuilder:
        """A plain material with an sRGB colour."""
        if name in self.world.meshes:
            return self.world.meshes[name]
        return self.mat(name, Material(kind, rgb=tuple(float(c) for c in tx.srgb_to_linear(rgb)), alpha=alpha))

    def textured(self, name: str, make: Any, metres: float, kind: str = "diffuse", alpha: float = 0.2,
                 **kw: Any) -> MeshBuilder:
        """A material whose texture ``make(rng, size, **kw)`` tiles every ``metres``."""
        if name in self.world.meshes:
            return self.world.meshes[name]
        tex = make(self.tex_rng(), self.tex_size(metres), **kw)
        return self.mat(name, Material(kind, texture=tex, alpha=alpha))

    def vary(self, color: tuple[float, float, float], amount: float = 0.08,
             hue: float = 1.0) -> tuple[float, float, float]:
        """A colour jittered by the layout stream (sRGB); ``hue`` scales the per-channel (tint) part."""
        c = np.clip(np.asarray(color) * (1 + amount * self.rng.uniform(-1, 1)) +
                    hue * amount * np.asarray(color) * self.rng.uniform(-0.5, 0.5, 3), 0, 1)
        return tuple(float(x) for x in c)

    def foliage(self, k: int) -> MeshBuilder:
        """Foliage material number ``k`` of this world (a few greens per world)."""
        greens = ((0.25, 0.38, 0.12), (0.2, 0.32, 0.1), (0.33, 0.42, 0.15), (0.18, 0.28, 0.14),
                  (0.4, 0.42, 0.16), (0.28, 0.35, 0.2))
        g = greens[k % len(greens)]
        return self.textured(f"leaves{k}", tx.leaves, 2.0, color=g)

    # ------------------------------------------------------------------ props
    def tree(self, base: np.ndarray, height: float, crown: float, kind: str) -> None:
        """A tree: trunk (tapered cylinder) and a crown of bumpy blobs, or a conifer of stacked cones."""
        rng = self.rng
        bark = self.textured("bark", tx.bark, 1.0, color=(0.35, 0.28, 0.22))
        leaves = self.foliage(int(rng.integers(0, 4)))
        b = np.asarray(base, float)
        trunk_r = 0.08 + 0.03 * height / 6 * rng.uniform(0.7, 1.3)
        if kind == "conifer":
            bark.cylinder(b, height * 0.35, (trunk_r, trunk_r * 0.7), segments=8, tile=1.0)
            tiers = int(rng.integers(3, 6))
            for t in range(tiers):
                y0 = height * (0.2 + 0.7 * t / tiers)
                r = crown * (1.0 - 0.7 * t / tiers)
                leaves.cylinder(b + [0, y0, 0], height * 0.8 / tiers * 1.4, (r, 0.05), segments=14, tile=2.0)
            return
        trunk_h = height * rng.uniform(0.35, 0.55)
        bark.cylinder(b, trunk_h + crown * 0.5, (trunk_r, trunk_r * 0.6), segments=8, tile=1.0)
        c = b + [0, trunk_h + crown * 0.9, 0]
        n = int(rng.integers(4, 9))
        for _ in range(n):
            off = rng.normal(size=3) * crown * np.array([0.45, 0.3, 0.45])
            r = crown * rng.uniform(0.45, 0.75)
            leaves.blob(c + off, (r, r * rng.uniform(0.7, 1.0), r), rng, subdiv=2, bumps=0.2, tile=2.0)

    def street_lamp(self, base: np.ndarray, height: float, arm_dir: np.ndarray, style: int) -> None:
        """A lamp post with an arm reaching over ``arm_dir`` (unit, horizontal) and a lamp head."""
        metal = self.solid(f"lamp_metal{style}", ((0.2, 0.22, 0.22), (0.3, 0.3, 0.28), (0.12, 0.14, 0.12))[style % 3],
                           "metal", 0.3)
        b = np.asarray(base, float)
        metal.cylinder(b, 0.6, 0.09, segments=10)
        metal.cylinder(b + [0, 0.6, 0], height - 0.6, (0.06, 0.045), segments=10)
        if style % 2 == 0:
            arm = np.asarray(arm_dir, float) * 1.2
            top = b + [0, height, 0]
            yaw = float(np.arctan2(arm[0], arm[2]))
            metal.box(top + arm / 2 - [0, 0.04, 0], (0.06, 0.06, 1.25), yaw=yaw)
            metal.box(top + arm - [0, 0.16, 0], (0.3, 0.14, 0.5), yaw=yaw, bottom=True)
            glow = self.solid("lamp_glass", (0.85, 0.85, 0.78), "glossy", 0.05)
            glow.box(top + arm - [0, 0.19, 0], (0.24, 0.03, 0.44), yaw=yaw, bottom=True)
        else:
            glow = self.solid("lamp_glass", (0.85, 0.85, 0.78), "glossy", 0.05)
            glow.cylinder(b + [0, height, 0], 0.5, (0.18, 0.22), segments=12)
            metal.cylinder(b + [0, height + 0.5, 0], 0.12, (0.26, 0.05), segments=12)

    def car(self, center: np.ndarray, yaw: float) -> None:
        """A car: body, cabin with glazing, wheels, lights and plates (length along local z)."""
        rng = self.rng
        k = int(rng.integers(0, len(CAR_COLORS)))
        paint = self.solid(f"paint{k}", CAR_COLORS[k], "glossy", 0.08)
        glass = self.solid("car_glass", (0.06, 0.07, 0.08), "glossy", 0.02)
        tyre = self.solid("tyre", (0.04, 0.04, 0.04))
        chrome = self.solid("chrome", (0.8, 0.8, 0.8), "metal", 0.15)
        red = self.solid("taillight", (0.6, 0.05, 0.04), "glossy", 0.05)
        white = self.solid("headlight", (0.9, 0.9, 0.85), "glossy", 0.05)
        L, W = rng.uniform(3.8, 4.9), rng.uniform(1.7, 1.95)
        hb = rng.uniform(0.55, 0.8)
        van = rng.random() < 0.15
        c = np.asarray(center, float)
        R = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])

        def at(x: float, y: float, z: float) -> np.ndarray:
            return c + R @ np.array([x, y, z])

        paint.box(at(0, 0.3, 0), (W, hb, L), yaw=yaw)
        if van:
            paint.box(at(0, 0.3 + hb, -0.3), (W * 0.98, 1.0, L * 0.75), yaw=yaw)
            glass.box(at(0, 0.3 + hb + 0.25, L * 0.375 - 0.3 + 0.01), (W * 0.9, 0.6, 0.02), yaw=yaw)
        else:
            ch = rng.uniform(0.45, 0.6)
            cl = L * rng.uniform(0.45, 0.6)
            paint.box(at(0, 0.3 + hb, -0.1), (W * 0.88, ch, cl), yaw=yaw)
            glass.box(at(0, 0.3 + hb + 0.08, -0.1), (W * 0.9, ch * 0.72, cl * 0.92), yaw=yaw)
        for sx in (-1, 1):
            for sz in (-1, 1):
                base = at(sx * W / 2 * 0.92, 0, sz * L * 0.32)
                m = MeshBuilder()
                m.cylinder([0, -0.33, 0], 0.22, 0.33, segments=14, cap=True)
                v, f, uv = m.arrays()
                # rotate the cylinder to a horizontal axis along local x, then place
                rot = R @ np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1]])
                v = v @ rot.T + base + [0, 0.33, 0] + R @ np.array([-0.11 * sx, 0, 0])
                tyre.add(v, f, uv)
        for sx in (-1, 1):
            red.box(at(sx * W * 0.38, 0.3 + hb * 0.65, -L / 2 - 0.01), (0.25, 0.12, 0.03), yaw=yaw)
            white.box(at(sx * W * 0.36, 0.3 + hb * 0.6, L / 2 + 0.01), (0.25, 0.12, 0.03), yaw=yaw)
        chrome.box(at(0, 0.3 + hb * 0.3, L / 2 + 0.02), (0.5, 0.11, 0.02), yaw=yaw)
        chrome.box(at(0, 0.3 + hb * 0.3, -L / 2 - 0.02), (0.5, 0.11, 0.02), yaw=yaw)

    def bench(self, center: np.ndarray, yaw: float) -> None:
        """A slatted park bench with metal legs (seat along local x)."""
        wood = self.textured("bench_wood", tx.wood_planks, 1.0, color=(0.5, 0.33, 0.2), planks=6)
        metal = self.solid("bench_metal", (0.12, 0.14, 0.13), "metal", 0.35)
        c = np.asarray(center, float)
        R = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
        L = self.rng.uniform(1.5, 2.2)
        for i in range(4):
            wood.box(c + R @ [0, 0.42, -0.2 + i * 0.13], (L, 0.04, 0.1), yaw=yaw, bottom=True)
        for i in range(3):
            wood.box(c + R @ [0, 0.55 + i * 0.13, 0.3], (L, 0.1, 0.04), yaw=yaw, bottom=True)
        for sx in (-0.42, 0.42):
            metal.box(c + R @ [sx * L, 0, 0], (0.06, 0.42, 0.55), yaw=yaw)
            metal.box(c + R @ [sx * L, 0.42, 0.3], (0.06, 0.5, 0.05), yaw=yaw)

    def building_style(self, k: int) -> dict:
        """A facade style: wall texture, window grid and a ground-floor shopfront (materials are created)."""
        rng = self.rng
        wall_c = WALL_COLORS[int(rng.integers(0, len(WALL_COLORS)))]
        kind = str(rng.choice(["brick", "brickphoto", "plaster", "concrete", "stone"]))
        tr = self.tex_rng()
        size = self.tex_size(4.0, hi=512)
        if kind == "brick":
            wall = tx.bricks(tr, size, rows=int(4 / 0.075), cols=int(4 / 0.23), color=wall_c,
                             mortar=(0.7, 0.68, 0.62), variation=0.12, photo=False) if size >= 128 else \
                tx.plaster(tr, size, wall_c)
        elif kind == "brickphoto":
            wall = tx.bricks(tr, size, rows=0, cols=0, color=wall_c, mortar=(0.7, 0.7, 0.7), variation=0.1,
                             photo=True)
        elif kind == "concrete":
            wall = tx.paving(tr, size, rows=2, cols=1, color=wall_c, grout=(0.3, 0.3, 0.3), variation=0.05)
        elif kind == "stone":
            wall = tx.paving(tr, size, rows=10, cols=5, color=wall_c, grout=(0.55, 0.53, 0.5), variation=0.08,
                             offset=0.5)
        else:
            wall = tx.plaster(tr, size, wall_c, rough=0.3, stains=0.35)
        floor_h = float(rng.uniform(2.9, 3.8))
        bay_w = float(rng.uniform(2.2, 4.2))
        win_w = float(bay_w * rng.uniform(0.35, 0.7))
        win_h = float(floor_h * rng.uniform(0.4, 0.65))
        sill = float(rng.uniform(0.7, floor_h - win_h - 0.25))
        ppm = min(self.px_per_m, 64.0)
        wall_tile = tx.resize(wall, max(4, int(4.0 * ppm)))
        frame = self.vary(((0.92, 0.92, 0.9), (0.2, 0.2, 0.2), (0.45, 0.3, 0.2), (0.6, 0.62, 0.6))[
            int(rng.integers(0, 4))])
        glass = self.vary((0.16, 0.19, 0.22), 0.3)
        bays, floors = 3, 2
        rgb, mask = tx.facade(tr, wall_tile, px_per_m=ppm, bay_w=bay_w, floor_h=floor_h, bays=bays,
                              floors=floors, win_w=win_w, win_h=win_h, sill=sill, frame=frame, glass=glass,
                              blinds=float(rng.uniform(0.0, 0.4)), lit=float(rng.uniform(0.0, 0.2)),
                              floor_band=bool(rng.random() < 0.4), band_color=self.vary(wall_c, 0.2))
        self.mat(f"facade{k}", Material("facade", texture=rgb, mask=mask))
        self.mat(f"wall{k}", Material("diffuse", texture=wall_tile))
        shop_w = float(rng.uniform(3.0, 6.0))
        sign = self.vary(((0.7, 0.1, 0.1), (0.1, 0.3, 0.6), (0.15, 0.15, 0.15), (0.85, 0.7, 0.2),
                          (0.1, 0.45, 0.25), (0.9, 0.9, 0.9))[int(rng.integers(0, 6))])
        srgb, smask = tx.facade(tr, wall_tile, px_per_m=ppm, bay_w=shop_w, floor_h=floor_h, bays=1, floors=1,
                                win_w=shop_w * 0.8, win_h=floor_h * 0.62, sill=0.3, frame=sign,
                                glass=self.vary((0.2, 0.2, 0.22), 0.3), blinds=0.0, lit=0.5,
                                floor_band=False, band_color=sign)
        y0 = int(round((0.3 + floor_h * 0.62 + 0.12) * ppm))
        srgb[y0:y0 + max(1, int(0.5 * ppm))] = tx.srgb_to_linear(sign)
        self.mat(f"shop{k}", Material("facade", texture=srgb, mask=smask))
        return {"k": k, "kind": kind, "floor_h": floor_h, "bay_w": bay_w, "bays": bays, "floors": floors,
                "shop_w": shop_w, "shops": bool(rng.random() < 0.6), "cornice": bool(rng.random() < 0.6),
                "frame": frame}

    def building(self, style: dict, front_center: np.ndarray, width: float, depth: float, height: float,
                 yaw: float) -> None:
        """A block whose front (local -z face) is centred at ``front_center`` on the ground."""
        k = style["k"]
        R = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
        f = np.asarray(front_center, float)
        center = f + R @ [0, 0, depth / 2]
        body = self.world.meshes[f"wall{k}"]
        body.box(center, (width, height, depth), yaw=yaw, tile=4.0, skip=("nz",))
        roof = self.textured("roof", tx.gravel, 3.0, color=(0.35, 0.34, 0.33))
        roof.box(center + [0, height, 0], (width + 0.3, 0.05, depth + 0.3), yaw=yaw)
        ex = R @ [1.0, 0, 0]
        out = R @ [0, 0, -1.0]
        p0 = f - ex * width / 2 + out * 0.01
        gf = style["floor_h"] if style["shops"] else 0.0
        block_w = style["bays"] * style["bay_w"]
        block_h = style["floors"] * style["floor_h"]
        # shift the window grid so it is centred on the facade
        nb = width / style["bay_w"]
        u0 = -(nb - np.floor(nb)) / 2 * style["bay_w"] / block_w
        fac = self.world.meshes[f"facade{k}"]
        if height > gf + 0.5:
            fac.quad(p0 + [0, gf, 0], ex * width, np.array([0, height - gf, 0]), uv0=(u0, 0.0),
                     uv1=(u0 + width / block_w, (height - gf) / block_h))
        if gf:
            ns = max(1, int(round(width / style["shop_w"])))
            self.world.meshes[f"shop{k}"].quad(p0, ex * width, np.array([0, gf, 0]), uv0=(0, 0), uv1=(ns, 1))
            awning = self.solid(f"awning{k % 3}", ((0.6, 0.12, 0.1), (0.15, 0.3, 0.2), (0.2, 0.2, 0.25))[k % 3])
            if self.rng.random() < 0.35:
                awning.box(f + out * 0.6 + [0, gf - 0.35, 0], (width * 0.9, 0.06, 1.2), yaw=yaw, bottom=True)
        if style["cornice"]:
            trim = self.solid(f"trim{k}", style["frame"])
            trim.box(f + out * 0.12 + [0, height - 0.35, 0], (width + 0.2, 0.35, 0.35), yaw=yaw, bottom=True)
            if gf:
                trim.box(f + out * 0.06 + [0, gf - 0.12, 0], (width, 0.15, 0.2), yaw=yaw, bottom=True)

    def sky(self, elevation: tuple[float, float] = (10.0, 60.0)) -> dict:
        """Draw sun and atmosphere parameters and store them on the world."""
        rng = self.rng
        sky = {"sun_elevation_deg": float(rng.uniform(*elevation)), "sun_azimuth_deg": float(rng.uniform(0, 360)),
               "turbidity": float(rng.uniform(2.0, 6.0)), "ground_albedo": float(rng.uniform(0.15, 0.35)),
               "sun_scale": 1.0, "sky_scale": 1.0}
        self.world.sky = sky
        return sky
