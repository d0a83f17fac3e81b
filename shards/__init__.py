"""The sample schema and webdataset shard writing/reading: the contract between the
generator (``thickgen``) and the trainer (``train_geometry``)."""
