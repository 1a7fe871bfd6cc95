"""Reports on labels: summaries and checks of shards and label folders, pair pictures, label
trajectories and pose files, the table of a labelling run, and the flow labels scored against the
exact synthetic truth (flow_truth)."""
