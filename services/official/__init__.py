"""Run the official Puppeteer checkpoints with our model code (issue 10).

``michelangelo``: the official Michelangelo (shapevae-256) keys <-> our ShapeEncoder; ``skeleton``: the official
skeleton checkpoint loader, HF-identical greedy generation and demo.py's post-processing / rig text. The mappings are
explicit and checked (every key consumed or listed as known-unused; missing / unexpected / mis-shaped keys are
errors that name the key).
"""
