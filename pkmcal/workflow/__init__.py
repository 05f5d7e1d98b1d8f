"""The workflow layer: procedures that drive a Rig (z and x-y scans), processing an x-y session,
the image review, a real rig's recordings, the engraving verification, and the calibration steps
session -> error map -> fit -> compensation -> verification."""
