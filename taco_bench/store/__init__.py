"""What goes on disk and how: whole-or-nothing writes, checksummed checkpoints, and the
names of a run folder's files."""
