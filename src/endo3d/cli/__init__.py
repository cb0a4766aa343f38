"""The command line (thin: parsing, progress and error lines; the work is in the library)."""
