"""The training loop of a stage: collect, update, evaluate, checkpoint (stage_loop.py), the
driver of one loop or a stack's (drive.py, stack.py), and what the loop holds: replay,
batch layout, train window, policies, evaluation, progress, videos, clean stops."""
