from .lss import LSSViewTransformer

__all__ = ['LSSViewTransformer']
