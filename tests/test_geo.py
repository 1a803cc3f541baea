import numpy as np

from rfodg_jax.terrain.world_frame import WorldFrame, world_frame_for


def test_world_frame_origin_and_axes():
    f = WorldFrame(origin_lat=21.2861, origin_lon=40.2247)
    x, y = f.from_wgs84([40.2247], [21.2861])
    np.testing.assert_allclose([x[0], y[0]], [0.0, 0.0], atol=1e-6)
    x, y = f.from_wgs84([40.2347, 40.2247], [21.2861, 21.2961])  # 0.01° east, 0.01° north
    assert x[0] > 1000 and abs(y[0]) < 1.0  # east is +x
    assert y[1] > 1100 and abs(x[1]) < 1e-6  # north is +y
    assert "+proj=tmerc" in f.proj and "+lat_0=21.286100000" in f.proj


def test_round_trip_below_1mm():
    f = WorldFrame(origin_lat=21.2861, origin_lon=40.2247)
    rng = np.random.default_rng(0)
    x = rng.uniform(-8000, 8000, 10000)
    y = rng.uniform(-5000, 5000, 10000)
    lon, lat = f.to_wgs84(x, y)
    assert lon.dtype == np.float64 and lat.dtype == np.float64
    x2, y2 = f.from_wgs84(lon, lat)
    assert np.max(np.hypot(x2 - x, y2 - y)) < 1e-3
    lon2, lat2 = f.to_wgs84(*f.from_wgs84(lon, lat))
    # 1 mm ≈ 9e-9 degrees
    assert np.max(np.abs(lon2 - lon)) < 9e-9 and np.max(np.abs(lat2 - lat)) < 9e-9


def test_frame_centred_on_footprint():
    f = world_frame_for("EPSG:4326", (40.1671, 21.2646, 40.2824, 21.3076))
    assert abs(f.origin_lon - 40.22475) < 1e-6 and abs(f.origin_lat - 21.2861) < 1e-6
