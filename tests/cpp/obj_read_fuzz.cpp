/// @file obj_read_fuzz.cpp
/// @brief The plain OBJ reader (obj_read.h) under AddressSanitizer + UBSan: each file named on
///        the command line is read into a heap block of exactly its size (a read past the end
///        is reported) and parsed; prints "<path>: read <nv> <nf>" or "<path>: refused".
#include <cstdio>
#include <fstream>
#include <iterator>
#include <memory>
#include <vector>

#include "sdfbake/obj_read.h"

int main(int argc, char** argv) {
    for (int i = 1; i < argc; ++i) {
        std::ifstream in(argv[i], std::ios::binary);
        const std::vector<char> bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
        std::unique_ptr<char[]> block(new char[bytes.size() ? bytes.size() : 1]);
        std::copy(bytes.begin(), bytes.end(), block.get());
        std::vector<double> V;
        std::vector<int64_t> F;
        if (sdfbake::read_plain_obj(block.get(), bytes.size(), V, F))
            std::printf("%s: read %zu %zu\n", argv[i], V.size() / 3, F.size() / 3);
        else
            std::printf("%s: refused\n", argv[i]);
    }
    return 0;
}
