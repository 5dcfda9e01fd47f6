"""The lowest layer: errors, the output layer and the result cache.

Every stage folder may import from here; nothing here imports a stage or the application.
"""
