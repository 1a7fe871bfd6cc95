"""One labelling run: whole sequences into shards; plan, skip what is finished, work in parallel, never
lose work.

Each shard holds a contiguous range of frame pairs and is labelled from scratch (the first pair of a
shard has no previous motion), so its content does not depend on the number of workers or on
interruptions. The modules, from the entry point down:

- driver: ``label_dataset``, plan the shards, the one result loop;
- writer, output: what becomes of a labelled shard, and the output folder (lock, ``manifest.json``,
  the one place a shard is written);
- start_poses: one world frame across a sequence's shards (ShardInfo.start_pose);
- pieces: pair ranges below the shard that keep every worker busy, assembled in order;
- local_pool, ray_pool: where pieces are labelled (this process, local processes, Ray tasks);
- jobs, label, records: the units of work, labelling a piece in a worker, pairs into shard records;
- summary: the figures of a run.
"""

from labelgen.run.driver import RunProgress, label_dataset
from labelgen.run.summary import RunSummary

__all__ = ["RunProgress", "RunSummary", "label_dataset"]
