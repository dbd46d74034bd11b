"""Particle feature extraction: the paper's pipeline (``paper``), the fast tracker
(``fast``), the background model they share (``background``), the RANSAC ellipse fit
(``ellipse``) and the hydrophone needle-tip detector (``needle``)."""
