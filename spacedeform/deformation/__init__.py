"""Deforming geometry through cage coordinates: bind once and apply poses (``binding``), one-pass
deformation in bounded memory (``one_pass``), what Jacobians give the geometry (``jacobians``), and
volumes by inverse mapping (``volume``)."""
