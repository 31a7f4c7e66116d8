#pragma once
// PK_HD marks per-element math that both backends compile: __host__ __device__ under nvcc,
// plain inline functions for the C++ compiler. kernels/ includes nothing from api/ or backends/.

#if defined(__CUDACC__)
#define PK_HD __host__ __device__ __forceinline__
#else
#define PK_HD inline
#endif
