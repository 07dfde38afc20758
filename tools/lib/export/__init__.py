"""The export's parts: streams (reading an episode), layout (the features), plan (the fps
grid), frames (decoding) and write (the dataset, built in staging and swapped in)."""
