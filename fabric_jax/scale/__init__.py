"""Scale-out: batch axes sharded over a device mesh (``sharding``) and multi-process runs (``distributed``)."""
