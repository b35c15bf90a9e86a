"""``arcs simulate SCENE.toml --out SESSION``: the survey simulator command
(``--random SEED`` instead of a scene file: a random scene, :mod:`arcs.sim.generate`)."""

from __future__ import annotations

import time

import click

from arcs.errors import ConfigError

__all__ = ["simulate_cmd"]


@click.command("simulate")
@click.argument("scene", type=click.Path(dir_okay=False), required=False)
@click.option("--random", "random_seed", type=int, default=None,
              help="Simulate the random scene of this seed (roads, mounts, structures, drive and "
                   "faults drawn from it) instead of a scene file; --seed defaults to it.")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False),
              help="Session folder to write (created).")
@click.option("--seed", default=None, type=int, help="Seed of every random draw (default 0).")
@click.option("--duration", "duration", type=float, default=None,
              help="Override vehicle.duration_s (s).")
@click.option("--no-noise", is_flag=True, help="No range/remission/IMU noise and no range bias.")
@click.option("--force", is_flag=True,
              help="Write into a non-empty output folder (a previous simulation is "
                   "replaced without it).")
@click.option("--write-scene", "write_scene", type=click.Path(dir_okay=False), default=None,
              help="With --random: also write the drawn scene as a scene TOML file.")
def simulate_cmd(scene, random_seed, out, seed, duration, no_noise, force, write_scene):
    """Simulate a survey session (streams + session.toml + truth) from a scene."""
    from arcs.sim.simulate import simulate
    from arcs.sim.truth import load_truth

    sc = None
    if random_seed is not None:
        if scene is not None:
            raise ConfigError("simulate: give a scene file or --random SEED, not both")
        from arcs.sim.generate import random_scene, random_scene_doc

        sc = random_scene(random_seed)
        if write_scene:
            import tomli_w

            doc = random_scene_doc(random_seed)
            doc.pop("random")
            with open(write_scene, "wb") as fh:
                tomli_w.dump(doc, fh)
        seed = random_seed if seed is None else seed
    elif scene is None:
        raise ConfigError("simulate: give a scene file (SCENE.toml) or --random SEED")
    t = time.perf_counter()
    folder = simulate(scene, out, seed=0 if seed is None else seed, noise=not no_noise,
                      duration_s=duration, overwrite=force, scene=sc)
    tr = load_truth(folder)
    click.echo(f"{folder}: {tr.distance_m:.1f} m in {time.perf_counter() - t:.1f} s")
    for st in tr.structures:
        for ln in st["lanes"]:
            d = ln["dense_driven"] or ln["dense"]
            s = ln["scanned"].get("overall")
            true = f"true {d['clearance_m']:.3f} m" if d else "true -"
            seen = f"scanned {s['clearance_m']:.3f} m ({s['sensor']})" if s else "not scanned"
            click.echo(f"  {st['id']:2d} {st['kind']:8s} {st['name'][:28]:28s} lane {ln['lane']}: "
                       f"{true}, {seen}")
