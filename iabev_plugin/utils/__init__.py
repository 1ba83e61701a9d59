from .io import atomic_path, atomic_paths, atomic_write, remove_stale_temporaries

__all__ = ['atomic_write', 'atomic_path', 'atomic_paths',
           'remove_stale_temporaries']
