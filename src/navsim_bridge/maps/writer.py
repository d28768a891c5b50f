"""Write nuPlan-schema GeoPackages with plain sqlite3, and whole map roots (json + four cities).

A layer is given as a list of records, each a dict with ``fid`` (int), ``geometry`` (shapely; absent for
attribute tables) and the schema's columns (:data:`~navsim_bridge.maps.schema.GPKG_LAYERS`). The writer
checks what nuPlan relies on and fails with a message naming the layer, feature and column:
unique integer fids, integer relation columns without NULLs, the geometry type of the layer.
"""
from __future__ import annotations

import json
import sqlite3
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from pdms.atomic_files import atomic_path

from .errors import MapError
from .gpkg import encode_geometry
from .schema import CITIES, GPKG_LAYERS, NUPLAN_MAP_VERSION, LayerSchema

__all__ = ["write_gpkg", "write_maps_root", "empty_layers"]

_GPKG_APPLICATION_ID = 0x47504B47  # "GPKG"
_GPKG_USER_VERSION = 10300          # GeoPackage 1.3

_SHAPE_OF_TYPE = {"POLYGON": ("Polygon", "MultiPolygon"), "LINESTRING": ("LineString",), "POINT": ("Point",)}


def empty_layers() -> dict[str, list[dict[str, Any]]]:
    """Every schema layer, no rows (what an unused city holds, plus ``meta``)."""
    return {name: [] for name in GPKG_LAYERS if name != "meta"}


def _srs_wkt(epsg: int) -> str:
    zone, north = epsg % 100, epsg < 32700
    return (
        f'PROJCS["WGS 84 / UTM zone {zone}{"N" if north else "S"}",GEOGCS["WGS 84",DATUM["WGS_1984",'
        'SPHEROID["WGS 84",6378137,298.257223563]],PRIMEM["Greenwich",0],UNIT["degree",0.0174532925199433]],'
        f'PROJECTION["Transverse_Mercator"],PARAMETER["latitude_of_origin",0],PARAMETER["central_meridian",'
        f'{zone * 6 - 183}],PARAMETER["scale_factor",0.9996],PARAMETER["false_easting",500000],'
        f'PARAMETER["false_northing",{0 if north else 10000000}],UNIT["metre",1],AUTHORITY["EPSG","{epsg}"]]'
    )


def _create_core_tables(con: sqlite3.Connection, epsg: int) -> None:
    con.execute(f"PRAGMA application_id = {_GPKG_APPLICATION_ID}")
    con.execute(f"PRAGMA user_version = {_GPKG_USER_VERSION}")
    con.execute(
        "CREATE TABLE gpkg_spatial_ref_sys (srs_name TEXT NOT NULL, srs_id INTEGER PRIMARY KEY, "
        "organization TEXT NOT NULL, organization_coordsys_id INTEGER NOT NULL, definition TEXT NOT NULL, "
        "description TEXT)"
    )
    con.executemany(
        "INSERT INTO gpkg_spatial_ref_sys VALUES (?, ?, ?, ?, ?, ?)",
        [
            ("Undefined cartesian SRS", -1, "NONE", -1, "undefined", "undefined cartesian coordinate reference system"),
            ("Undefined geographic SRS", 0, "NONE", 0, "undefined", "undefined geographic coordinate reference system"),
            (f"WGS 84 / UTM EPSG:{epsg}", epsg, "EPSG", epsg, _srs_wkt(epsg), None),
        ],
    )
    con.execute(
        "CREATE TABLE gpkg_contents (table_name TEXT NOT NULL PRIMARY KEY, data_type TEXT NOT NULL, "
        "identifier TEXT UNIQUE, description TEXT DEFAULT '', last_change DATETIME NOT NULL DEFAULT "
        "(strftime('%Y-%m-%dT%H:%M:%fZ','now')), min_x DOUBLE, min_y DOUBLE, max_x DOUBLE, max_y DOUBLE, "
        "srs_id INTEGER)"
    )
    con.execute(
        "CREATE TABLE gpkg_geometry_columns (table_name TEXT NOT NULL, column_name TEXT NOT NULL, "
        "geometry_type_name TEXT NOT NULL, srs_id INTEGER NOT NULL, z TINYINT NOT NULL, m TINYINT NOT NULL, "
        "CONSTRAINT pk_geom_cols PRIMARY KEY (table_name, column_name))"
    )


def _check_value(layer: str, fid: Any, col: str, sql: str, value: Any, nullable: bool) -> Any:
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        if sql == "INTEGER" and not nullable:
            raise MapError(f"layer '{layer}' feature {fid}: integer column '{col}' must not be NULL/NaN")
        return None
    if sql == "INTEGER":
        if isinstance(value, (bool, np.bool_)) or not float(value).is_integer():
            raise MapError(f"layer '{layer}' feature {fid}: column '{col}' must be an integer, got {value!r}")
        return int(value)
    if sql == "REAL":
        return float(value)
    return str(value)


def _write_layer(con: sqlite3.Connection, name: str, schema: LayerSchema, rows: Sequence[Mapping[str, Any]],
                 epsg: int) -> None:
    col_defs = "".join(f', "{c}" {t}' for c, t in schema.columns)
    if schema.geometry_type is None:
        con.execute(f'CREATE TABLE "{name}" (fid INTEGER PRIMARY KEY AUTOINCREMENT{col_defs})')
        con.execute("INSERT INTO gpkg_contents (table_name, data_type, identifier) VALUES (?, 'attributes', ?)",
                    (name, name))
    else:
        con.execute(f'CREATE TABLE "{name}" (fid INTEGER PRIMARY KEY AUTOINCREMENT, geom {schema.geometry_type}{col_defs})')
        con.execute("INSERT INTO gpkg_geometry_columns VALUES (?, 'geom', ?, ?, 0, 0)", (name, schema.geometry_type, epsg))
    seen: set[int] = set()
    values, bounds = [], []
    for k, row in enumerate(rows):
        fid = row.get("fid")
        if fid is None or isinstance(fid, bool) or not float(fid).is_integer():
            raise MapError(f"layer '{name}' row {k}: 'fid' must be an integer, got {fid!r}")
        fid = int(fid)
        if fid in seen:
            raise MapError(f"layer '{name}': duplicate fid {fid}")
        seen.add(fid)
        unknown = set(row) - {"fid", "geometry"} - {c for c, _ in schema.columns}
        if unknown:
            raise MapError(f"layer '{name}' feature {fid}: unknown columns {sorted(unknown)}")
        cells = [fid]
        if schema.geometry_type is not None:
            geom = row.get("geometry")
            if geom is None or geom.is_empty:
                raise MapError(f"layer '{name}' feature {fid}: missing or empty geometry")
            if geom.geom_type not in _SHAPE_OF_TYPE[schema.geometry_type]:
                raise MapError(f"layer '{name}' feature {fid}: {geom.geom_type} in a {schema.geometry_type} layer")
            if schema.geometry_type == "LINESTRING" and geom.length <= 0:
                raise MapError(f"layer '{name}' feature {fid}: zero-length polyline")
            cells.append(encode_geometry(geom, epsg))
            bounds.append(geom.bounds)
        for col, sql in schema.columns:
            cells.append(_check_value(name, fid, col, sql, row.get(col), col in schema.nullable or sql != "INTEGER"))
        values.append(cells)
    if values:
        marks = ", ".join("?" * len(values[0]))
        con.executemany(f'INSERT INTO "{name}" VALUES ({marks})', values)
    if schema.geometry_type is not None:
        b = np.array(bounds).reshape(-1, 4)
        ext = (b[:, 0].min(), b[:, 1].min(), b[:, 2].max(), b[:, 3].max()) if len(b) else (None,) * 4
        con.execute(
            "INSERT INTO gpkg_contents (table_name, data_type, identifier, min_x, min_y, max_x, max_y, srs_id) "
            "VALUES (?, 'features', ?, ?, ?, ?, ?, ?)", (name, name, *ext, epsg)
        )


def write_gpkg(path: str | Path, layers: Mapping[str, Sequence[Mapping[str, Any]]], epsg: int) -> Path:
    """Write one ``map.gpkg``: a ``meta`` layer (projectedCoordSystem = EPSG:<epsg>) plus ``layers``.

    Layers of the schema that are not given are written empty, so every layer nuPlan may open exists.
    The file is written to a temporary name and renamed, so readers never see half a map.
    """
    path = Path(path)
    unknown = set(layers) - set(GPKG_LAYERS)
    if unknown:
        raise MapError(f"unknown GPKG layers {sorted(unknown)}; known: {sorted(GPKG_LAYERS)}")
    with atomic_path(path) as tmp:
        con = sqlite3.connect(tmp)
        try:
            _create_core_tables(con, epsg)
            meta = [{"fid": 1, "key": "projectedCoordSystem", "value": f"EPSG:{epsg}"}]
            _write_layer(con, "meta", GPKG_LAYERS["meta"], meta, epsg)
            for name, schema in GPKG_LAYERS.items():
                if name != "meta":
                    _write_layer(con, name, schema, layers.get(name, []), epsg)
            con.commit()
        finally:
            con.close()
    return path


def write_maps_root(maps_root: str | Path, city_layers: Mapping[str, Mapping[str, Sequence[Mapping[str, Any]]]],
                    version: str = NUPLAN_MAP_VERSION) -> Path:
    """Write ``<maps_root>/<version>.json`` and ``<city>/<city version>/map.gpkg`` for all four cities.

    ``city_layers`` maps city name -> layers; cities not given get every layer empty. An empty
    ``.maplocks/`` folder is created too, so nuPlan's GPKGMapsDB also works on a read-only copy.
    """
    maps_root = Path(maps_root)
    unknown = set(city_layers) - set(CITIES)
    if unknown:
        raise MapError(f"unknown map names {sorted(unknown)}; nuPlan map names are {sorted(CITIES)}")
    for city, info in CITIES.items():
        write_gpkg(maps_root / city / info.version / "map.gpkg", city_layers.get(city, empty_layers()), info.epsg)
    index = {city: {"version": info.version, "layers": {}} for city, info in CITIES.items()}
    (maps_root / f"{version}.json").write_text(json.dumps(index, indent=2, sort_keys=True) + "\n")
    (maps_root / ".maplocks").mkdir(exist_ok=True)
    return maps_root
