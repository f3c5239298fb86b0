"""Every figure of rdv-sumo, in one look (`style`), on Matplotlib's Figure API (no pyplot):

- `mission` (energy, distance, fit of one mission), `history` (a profile's band), `report` (the
  batch report's figures, from the data frames `rdv_sumo.batch.report` computes);
- `rundata` (a run folder, or a mission result before it is written, as the drawings read it),
  `network` (a SUMO network's lanes and geo-reference), `map` (map.png), `animate` (the video
  of `rdv-sumo animate`), `export` (the GeoJSON of `rdv-sumo export`).

viz may import mission/, history/, worlds/ and the leaves, never batch/ or cli/.
"""
