"""The live pipeline: frames in from a video file, a capture device, a folder or the simulator;
pattern frames processed in a worker; white-light frames passed through with the overlays drawn on them.

``sources`` (I/O: where frames come from), ``alternation`` (which frames carry the pattern),
``overlay`` (overlays as sparse pixels, composited cheaply), ``process`` (a pattern frame to a result
and its overlay), ``sinks`` (annotated video, window, JSON lines) and ``pipeline`` (the threads that
tie them together).
"""
