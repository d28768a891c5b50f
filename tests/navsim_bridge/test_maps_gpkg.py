"""GPKG writer/reader round trip, GeoPackage binary parsing, nuPlan schema details, errors."""
from __future__ import annotations

import json
import sqlite3
import struct

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Point, box

from navsim_bridge.maps import (
    CITIES, GPKG_LAYERS, MapBuilder, MapError, MapLayer, MapLayerMissingError, MapObjectNotFoundError,
    decode_geometry, encode_geometry, load_map, write_gpkg, write_maps_root,
)
from navsim_bridge.maps import gpkg as gpkg_io

CITY = "us-pa-pittsburgh-hazelwood"
X0, Y0 = CITIES[CITY].origin_xy


def _straight(x0: float, x1: float, y: float, n: int = 11) -> np.ndarray:
    return np.column_stack([np.linspace(X0 + x0, X0 + x1, n), np.full(n, Y0 + y)])


def _two_roadblocks(builder: MapBuilder):
    """Eastbound road: roadblock A (x 0..100), an intersection (100..120), roadblock B (120..220)."""
    bounds = lambda x0, x1: [_straight(x0, x1, y) for y in (0.0, -3.5, -7.0)]  # left -> right, driving east
    a, a_lanes = builder.add_roadblock(bounds(0, 100), speed_limit_mps=13.4)
    b, b_lanes = builder.add_roadblock(bounds(120, 220), speed_limit_mps=None)
    inter = builder.add_area("intersections", box(X0 + 100, Y0 - 10, X0 + 120, Y0 + 10), intersection_type_fid=0)
    rbc = builder.add_roadblock_connector(a, b, inter)
    conns = [
        builder.add_lane_connector(rbc, la, lb, _straight(100, 120, y, 5), 3.5, 10.0, inter)
        for la, lb, y in zip(a_lanes, b_lanes, (-1.75, -5.25))
    ]
    return a, a_lanes, b, b_lanes, inter, rbc, conns


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("maps")
    builder = MapBuilder()
    ids = _two_roadblocks(builder)
    builder.add_area("carpark_areas", box(X0 + 10, Y0 - 30, X0 + 40, Y0 - 12))
    builder.add_area("crosswalks", box(X0 + 96, Y0 - 7, X0 + 99, Y0))
    write_maps_root(root, {CITY: builder.layers()})
    return root, builder, ids


def test_round_trip_geometry_ids_and_graph(world):
    root, builder, (a, a_lanes, b, b_lanes, inter, rbc, conns) = world
    m = load_map(root, CITY)
    assert m.projection == "EPSG:32617"
    lanes = m.objects(MapLayer.LANE)
    assert sorted(lanes) == sorted(str(i) for i in a_lanes + b_lanes)
    lane0 = m.get_one("LANE", a_lanes[0])
    assert lane0.roadblock_id == str(a) and lane0.lane_index == 0
    assert lane0.speed_limit_mps == pytest.approx(13.4)
    assert m.get_one("LANE", b_lanes[0]).speed_limit_mps is None
    assert lane0.right_lane_id == str(a_lanes[1]) and lane0.left_lane_id is None
    np.testing.assert_allclose(lane0.baseline_path.poses[:, :2], builder.lanes[a_lanes[0]].baseline)
    np.testing.assert_allclose(lane0.baseline_path.poses[:, 2], 0.0, atol=1e-12)
    assert lane0.baseline_path.length == pytest.approx(100.0)
    assert lane0.outgoing_ids == (str(conns[0]),) and lane0.incoming_ids == ()
    conn = m.get_one(MapLayer.LANE_CONNECTOR, conns[0])
    assert conn.incoming_ids == (str(a_lanes[0]),) and conn.outgoing_ids == (str(b_lanes[0]),)
    assert conn.roadblock_id == str(rbc) and conn.intersection_id == str(inter)
    assert conn.polygon.area == pytest.approx(20 * 3.5, rel=1e-6)
    rb = m.get_one("ROADBLOCK", a)
    assert rb.interior_ids == tuple(str(i) for i in a_lanes)
    assert rb.outgoing_ids == (str(rbc),) and rb.incoming_ids == ()
    assert rb.polygon.area == pytest.approx(700.0)
    rbconn = m.get_one("ROADBLOCK_CONNECTOR", rbc)
    assert rbconn.incoming_ids == (str(a),) and rbconn.outgoing_ids == (str(b),)
    assert set(rbconn.interior_ids) == {str(c) for c in conns}
    assert m.roadblock_or_connector(rbc).id == str(rbc)
    assert m.lane_or_connector(conns[1]).id == str(conns[1])
    assert m.get("ROADBLOCK", 999999) is None


def test_spatial_queries(world):
    root, _, (a, a_lanes, b, _, inter, _, _) = world
    m = load_map(root, CITY)
    assert [r.id for r in m.proximal("ROADBLOCK", X0 + 50, Y0 - 3, 5.0)] == [str(a)]
    assert {r.id for r in m.proximal("ROADBLOCK", X0 + 110, Y0 - 3, 15.0)} == {str(a), str(b)}
    assert [i.id for i in m.proximal(MapLayer.INTERSECTION, X0 + 110, Y0, 1.0)] == [str(inter)]
    hits = m.query("LANE", Point(X0 + 50, Y0 - 1.0), predicate="within")
    assert [h.id for h in hits] == [str(a_lanes[0])]
    assert m.query("LANE", Point(X0 + 50, Y0 + 50), predicate="intersects") == []
    assert len(m.objects("CARPARK_AREA")) == 1 and len(m.objects("CROSSWALK")) == 1


def test_unused_cities_have_all_layers_and_meta(world):
    root = world[0]
    index = json.loads((root / "nuplan-maps-v1.0.json").read_text())
    assert sorted(index) == sorted(CITIES)
    assert (root / ".maplocks").is_dir()
    for city, info in CITIES.items():
        assert index[city]["version"] == info.version
        m = load_map(root, city)
        assert m.projection == f"EPSG:{info.epsg}"
        assert set(GPKG_LAYERS) <= set(m.layer_names())
    assert load_map(root, "sg-one-north").objects("LANE_CONNECTOR") == {}


def test_nuplan_schema_details(world):
    root = world[0]
    path = root / CITY / CITIES[CITY].version / "map.gpkg"
    con = sqlite3.connect(path)
    assert con.execute("PRAGMA application_id").fetchone()[0] == 0x47504B47
    # meta: an attributes table (no geometry column) with projectedCoordSystem
    assert con.execute("SELECT data_type FROM gpkg_contents WHERE table_name='meta'").fetchone() == ("attributes",)
    assert con.execute("SELECT count(*) FROM gpkg_geometry_columns WHERE table_name='meta'").fetchone() == (0,)
    assert con.execute("SELECT value FROM meta WHERE key='projectedCoordSystem'").fetchone() == ("EPSG:32617",)
    # every feature layer declares the UTM srs, and the srs row names EPSG
    srs = dict(con.execute("SELECT table_name, srs_id FROM gpkg_geometry_columns").fetchall())
    assert set(srs.values()) == {32617} and "lanes_polygons" in srs
    assert con.execute("SELECT organization, organization_coordsys_id FROM gpkg_spatial_ref_sys WHERE srs_id=32617"
                       ).fetchone() == ("EPSG", 32617)
    # integer primary key fid; integer relation columns hold integers only
    info = {r[1]: (r[2], r[5]) for r in con.execute("PRAGMA table_info(lanes_polygons)")}
    assert info["fid"] == ("INTEGER", 1) and info["lane_fid"][0] == "INTEGER"
    assert con.execute("SELECT count(*) FROM lanes_polygons WHERE lane_fid != fid").fetchone() == (0,)
    for table, col in [("lanes_polygons", "lane_group_fid"), ("lane_connectors", "exit_lane_fid"),
                       ("lane_connectors", "entry_lane_fid"), ("lane_connectors", "lane_group_connector_fid"),
                       ("lane_group_connectors", "from_lane_group_fid"), ("lane_group_connectors", "to_lane_group_fid"),
                       ("gen_lane_connectors_scaled_width_polygons", "lane_connector_fid")]:
        types = {r[0] for r in con.execute(f"SELECT typeof({col}) FROM {table}")}
        assert types == {"integer"}, (table, col, types)
    # exactly one baseline per lane and per connector, the other column NULL
    n_lanes = con.execute("SELECT count(*) FROM lanes_polygons").fetchone()[0]
    n_conn = con.execute("SELECT count(*) FROM lane_connectors").fetchone()[0]
    rows = con.execute("SELECT lane_fid, lane_connector_fid FROM baseline_paths").fetchall()
    assert len(rows) == n_lanes + n_conn
    assert all((lf is None) != (cf is None) for lf, cf in rows)
    assert len({lf for lf, _ in rows if lf is not None}) == n_lanes
    # ids unique across lanes and connectors, roadblocks and roadblock connectors
    ids = [r[0] for t in ("lanes_polygons", "lane_connectors", "lane_groups_polygons", "lane_group_connectors")
           for r in con.execute(f"SELECT fid FROM {t}")]
    assert len(ids) == len(set(ids))
    con.close()


def test_geopackage_header_variants():
    poly = box(1.0, 2.0, 3.0, 5.0)
    wkb_le = shapely.to_wkb(poly, byte_order=1)
    blob = encode_geometry(poly, 32617)
    assert blob[:2] == b"GP" and blob[3] == 0b11 and struct.unpack("<i", blob[4:8])[0] == 32617
    assert struct.unpack("<4d", blob[8:40]) == (1.0, 3.0, 2.0, 5.0)
    assert decode_geometry(blob).equals(poly)
    no_env_big_endian = b"GP" + bytes([0, 0b0000_0000]) + struct.pack(">i", 0) + shapely.to_wkb(poly, byte_order=0)
    assert decode_geometry(no_env_big_endian).equals(poly)
    xyz_env = b"GP" + bytes([0, 0b0000_0101]) + struct.pack("<i", 7) + b"\0" * 48 + wkb_le
    assert decode_geometry(xyz_env).equals(poly)
    assert decode_geometry(b"GP" + bytes([0, 0b0001_0001]) + struct.pack("<i", 0) + wkb_le) is None
    assert decode_geometry(None) is None
    with pytest.raises(MapError, match="not a GeoPackage geometry"):
        decode_geometry(b"XX" + wkb_le)


def test_clear_errors(tmp_path, world):
    root = world[0]
    with pytest.raises(MapError, match="unknown map name 'las_vegas'"):
        load_map(root, "las_vegas")
    with pytest.raises(MapError, match="nuplan-maps-v1.0.json"):
        load_map(tmp_path, CITY)
    m = load_map(root, CITY)
    with pytest.raises(MapObjectNotFoundError, match="no LANE with id '123'"):
        m.get_one("LANE", 123)
    with pytest.raises(ValueError, match="unknown map layer"):
        m.objects("LANES")
    with pytest.raises(MapLayerMissingError, match="no layer 'traffic_lights'"):
        m.table("traffic_lights")
    # a city whose gpkg is missing, then a file that is not a GeoPackage
    bad = tmp_path / "bad"
    write_maps_root(bad, {})
    gpkg_path = bad / CITY / CITIES[CITY].version / "map.gpkg"
    gpkg_path.unlink()
    with pytest.raises(MapError, match="map file not found"):
        load_map(bad, CITY)
    gpkg_path.write_text("not sqlite")
    with pytest.raises(MapError, match="is not a GeoPackage"):
        load_map(bad, CITY)


def test_missing_layer_and_meta(tmp_path):
    path = tmp_path / "m.gpkg"
    write_gpkg(path, {}, 32617)
    con = sqlite3.connect(path)
    con.execute("DROP TABLE lanes_polygons")
    con.execute("DELETE FROM meta")
    con.commit()
    con.close()
    with pytest.raises(MapError, match="no row key='projectedCoordSystem'"):
        from navsim_bridge.maps import MapAPI
        MapAPI(path, CITY)
    con = gpkg_io.open_gpkg(path)
    with pytest.raises(MapLayerMissingError, match="no layer 'lanes_polygons'"):
        gpkg_io.read_layer(con, "lanes_polygons", path)


def test_writer_rejects_what_nuplan_would_misread(tmp_path):
    line = LineString([(0, 0), (1, 0)])
    with pytest.raises(MapError, match="'exit_lane_fid' must not be NULL"):
        write_gpkg(tmp_path / "a.gpkg", {"lane_connectors": [{"fid": 1, "geometry": line, "exit_lane_fid": None,
                                                              "entry_lane_fid": 2, "lane_group_connector_fid": 3,
                                                              "intersection_fid": 4}]}, 32617)
    with pytest.raises(MapError, match="'lane_group_fid' must be an integer"):
        write_gpkg(tmp_path / "b.gpkg", {"lanes_polygons": [{"fid": 1, "geometry": box(0, 0, 1, 1), "lane_fid": 1,
                                                             "lane_group_fid": 2.5, "lane_index": 0,
                                                             "left_boundary_fid": 1, "right_boundary_fid": 1,
                                                             "lane_type_fid": 0}]}, 32617)
    with pytest.raises(MapError, match="duplicate fid 1"):
        write_gpkg(tmp_path / "c.gpkg", {"crosswalks": [{"fid": 1, "geometry": box(0, 0, 1, 1)}] * 2}, 32617)
    with pytest.raises(MapError, match="zero-length"):
        write_gpkg(tmp_path / "d.gpkg", {"boundaries": [{"fid": 1, "geometry": LineString([(0, 0), (0, 0)]),
                                                         "boundary_type_fid": 2}]}, 32617)
    assert not list(tmp_path.iterdir())  # no map and no temporary file left by a failed write
