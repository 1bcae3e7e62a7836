"""(being written)"""

CLASSES: tuple = ()
