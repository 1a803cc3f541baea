engine: mjx             # mjx: MuJoCo MJX; rigid_body: the same vehicle's dynamics in closed form (README: Performance)
rate_hz: 200.0          # physics step rate (Euler)
terrain_contact: false  # true: MJX sphere-heightfield contact (≈5× slower on CPU); false: crash check by height query
touch_tolerance_m: null # crashed when the collision sphere is this close to h(x, y); null: 0 m, or 0.05 m with contact
batch_size: 1024        # flights simulated at once (vmap); rounded to whole shards
chunk_s: 10.0           # simulated seconds per jitted scan; bounds memory per batch
shard: true             # spread each batch over all local accelerators (jax.sharding; a no-op on one device)
