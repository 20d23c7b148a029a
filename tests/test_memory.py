"""The process's allocator settings (fmatch_cli.memory)."""
import platform
import unittest

import torch

from fmatch_cli import memory


class TestReuseFreedBlocks(unittest.TestCase):
    def test_set_once_on_glibc_and_blocks_still_freed_and_reused(self):
        ok = memory.reuse_freed_blocks()
        self.assertIs(memory.reuse_freed_blocks(), ok)                      # once per process
        if platform.system() == "Linux" and platform.libc_ver()[0] == "glibc":
            self.assertTrue(ok)
        for _ in range(3):                                                   # 16 MB blocks, as the searches make
            D = torch.ones(838, 5000)
            self.assertEqual(float(D.sum()), 838 * 5000)
            del D


if __name__ == "__main__":
    unittest.main()
