"""Golden values: recorded cases of the official code, checked against ogc_ref, and exported.

`check.run_check(dir)` compares every case of `dir/manifest.json` with ogc_ref;
`export.run_export(src, out)` writes the same cases computed by ogc_ref in float64.
The per-op glue (stored arrays -> ogc_ref call -> arrays under the golden key names) lives in
`golden/adapters/`, one file per floor-1..3 module.
"""
