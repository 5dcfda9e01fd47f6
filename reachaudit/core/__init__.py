"""The lowest layer: errors, the output layer, the result cache, the executors and
progress reporting.

Every stage folder may import from here; nothing here imports a stage or the application.
"""
