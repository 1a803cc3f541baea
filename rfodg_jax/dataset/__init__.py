"""The on-disk dataset format, both ways: the column table (:mod:`.columns`), the manifest
(:mod:`.manifest`), atomic writes (:mod:`.atomic`), the row spool (:mod:`.spool`), Parquet shards
(:mod:`.shards`), the reader (:mod:`.reader`), sensor poses of rows (:mod:`.poses`) and the training
loaders (:mod:`.loaders`)."""
