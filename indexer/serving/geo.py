"""The geographic filter of a query: the indexed images whose tree is near (lat, lon)."""

from __future__ import annotations

import math

import numpy as np
from sqlalchemy import ColumnElement, select

from indexer.store.database import Store
from indexer.store.schema import ImageRecord, SignatureRecord, Surface, Tree

EARTH_RADIUS_KM = 6371.0088


def haversine_km(lat: float, lon: float, lats: np.ndarray, lons: np.ndarray) -> np.ndarray:
    """Great-circle distance in km from (lat, lon) to each of lats (n,), lons (n,) -> (n,)."""
    p1, l1 = math.radians(lat), math.radians(lon)
    p2, l2 = np.radians(np.asarray(lats, np.float64)), np.radians(np.asarray(lons, np.float64))
    a = np.sin((p2 - p1) / 2) ** 2 + math.cos(p1) * np.cos(p2) * np.sin((l2 - l1) / 2) ** 2
    return 2 * EARTH_RADIUS_KM * np.arcsin(np.sqrt(np.clip(a, 0.0, 1.0)))


def near_box(lat: float, lon: float, radius_km: float) -> ColumnElement[bool]:
    """A SQL condition on `Tree.latitude` / `Tree.longitude` holding for every tree within
    radius_km of (lat, lon) (a bounding box, across the antimeridian too); exact distances are
    then `haversine_km`'s."""
    dlat = math.degrees(radius_km / EARTH_RADIUS_KM)
    coslat = max(math.cos(math.radians(lat)), 1e-6)
    dlon = min(180.0, math.degrees(radius_km / (EARTH_RADIUS_KM * coslat)))
    lat_lo, lat_hi = lat - dlat, lat + dlat
    near = Tree.latitude.between(lat_lo, lat_hi)
    if dlon < 180.0 and lat_hi < 90.0 and lat_lo > -90.0:
        lon_lo, lon_hi = lon - dlon, lon + dlon
        if lon_lo < -180.0:
            lon_box = (Tree.longitude >= lon_lo + 360.0) | (Tree.longitude <= lon_hi)
        elif lon_hi > 180.0:
            lon_box = (Tree.longitude >= lon_lo) | (Tree.longitude <= lon_hi - 360.0)
        else:
            lon_box = Tree.longitude.between(lon_lo, lon_hi)
        near = near & lon_box
    return near


def admissible_image_ids(store: Store, lat: float, lon: float, radius_km: float, *,
                         descriptor_model: str, vocabulary_version: str) -> np.ndarray:
    """Ids (n,) int64 of indexed images (a signature of this model and vocabulary) whose tree is
    within radius_km of (lat, lon) or has no location. A bounding box in SQL (portable), then
    the exact haversine in numpy."""
    query = (select(ImageRecord.id, Tree.latitude, Tree.longitude)
             .join(Surface, ImageRecord.surface_id == Surface.id)
             .join(Tree, Surface.tree_id == Tree.id)
             .join(SignatureRecord, SignatureRecord.image_id == ImageRecord.id)
             .where(SignatureRecord.descriptor_model == descriptor_model,
                    SignatureRecord.vocabulary_version == vocabulary_version))
    near = near_box(lat, lon, radius_km)
    query = query.where(Tree.latitude.is_(None) | Tree.longitude.is_(None) | near)
    with store.sessionmaker() as session:
        rows = session.execute(query).all()
    if not rows:
        return np.zeros(0, np.int64)
    ids = np.fromiter((r[0] for r in rows), np.int64, len(rows))
    lats = np.array([np.nan if r[1] is None else r[1] for r in rows], np.float64)
    lons = np.array([np.nan if r[2] is None else r[2] for r in rows], np.float64)
    located = ~(np.isnan(lats) | np.isnan(lons))
    keep = ~located
    if located.any():
        keep[located] = haversine_km(lat, lon, lats[located], lons[located]) <= radius_km
    return ids[keep]
