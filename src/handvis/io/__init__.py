"""Files in and out: weight files (safe loading, our folder format) and their cache, atomic writes, image headers, devices and dtypes, spawned workers."""
