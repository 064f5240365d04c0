"""Data makers, apart from the readers in :mod:`predzoo.data`: SUMO-town (:mod:`~predzoo.synth.sumo_town`),
the nuScenes-format writer both it and the test fixture use (:mod:`~predzoo.synth.nuscenes_format`), and
the small known-geometry fixture (:mod:`~predzoo.synth.fixture`). What they write is read back by the
dataset plugins exactly as real data is."""
