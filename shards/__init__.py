"""The sample schema and webdataset shard writing/reading: the contract between the
generator (``thickgen``) and the trainer (``train_geometry``); also the command-line plumbing
both of their CLIs share (:mod:`shards.cli`)."""
