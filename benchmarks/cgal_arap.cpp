// CGAL's Surface_mesh_deformation (CGAL 5.5, Debian's libcgal-dev; its default Eigen SparseLU solver
// and cotangent weights) timed on the same mesh, handles and targets as bench_arap.py, for the
// same-run ratio. Built (g++ -O3 -march=native, the build most favourable to CGAL) and run by bench_arap.py:
//
//     cgal_arap ALGORITHM ITERATIONS REPEATS INPUT OUTPUT
//
// ALGORITHM: original (ORIGINAL_ARAP), rims (SPOKES_AND_RIMS) or sre (SRE_ARAP, its default alpha
// 0.02 times the surface area). INPUT (text): "V F K", V lines "x y z", F lines "a b c", K lines
// "vertex tx ty tz". Every vertex is in the region of interest, the K handles are its control
// vertices. Each repeat is a new pose: the rest positions (reset(), the factorisation kept), the
// targets set, ITERATIONS iterations. Prints one JSON object (preprocess_s: the factorisation,
// pose_s: the best repeat) and writes the deformed vertices to OUTPUT (V lines "x y z").
#include <CGAL/Simple_cartesian.h>
#include <CGAL/Surface_mesh.h>
#include <CGAL/Surface_mesh_deformation.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <fstream>
#include <iostream>
#include <string>
#include <vector>

typedef CGAL::Simple_cartesian<double> Kernel;
typedef Kernel::Point_3 Point;
typedef CGAL::Surface_mesh<Point> Mesh;
typedef Mesh::Vertex_index Vertex;

struct Handle {
    unsigned vertex;
    Point target;
};

static double now()
{
    return std::chrono::duration<double>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

template <CGAL::Deformation_algorithm_tag TAG>
static int run(Mesh &mesh, const std::vector<Handle> &handles, unsigned iterations, int repeats,
               const char *output)
{
    CGAL::Surface_mesh_deformation<Mesh, CGAL::Default, CGAL::Default, TAG> deform(mesh);
    deform.insert_roi_vertices(mesh.vertices().begin(), mesh.vertices().end());
    for (const Handle &h : handles)
        deform.insert_control_vertex(Vertex(h.vertex));
    double start = now();
    if (!deform.preprocess()) {
        std::cerr << "cgal_arap: preprocess() failed (the system has no factorisation)\n";
        return 1;
    }
    const double preprocess = now() - start;
    double best = 1e300;
    for (int r = 0; r < repeats; ++r) {
        start = now();
        deform.reset();
        for (const Handle &h : handles)
            deform.set_target_position(Vertex(h.vertex), h.target);
        deform.deform(iterations, 0.0);
        best = std::min(best, now() - start);
    }
    std::ofstream out(output);
    out.precision(17);
    for (Vertex v : mesh.vertices())
        out << mesh.point(v).x() << " " << mesh.point(v).y() << " " << mesh.point(v).z() << "\n";
    std::printf("{\"preprocess_s\": %.6f, \"pose_s\": %.6f}\n", preprocess, best);
    return out ? 0 : 1;
}

int main(int argc, char **argv)
{
    if (argc != 6) {
        std::cerr << "usage: cgal_arap original|rims|sre ITERATIONS REPEATS INPUT OUTPUT\n";
        return 2;
    }
    const std::string algorithm = argv[1];
    const unsigned iterations = std::stoul(argv[2]);
    const int repeats = std::stoi(argv[3]);
    std::ifstream in(argv[4]);
    std::size_t n_vertices, n_faces, n_handles;
    if (!(in >> n_vertices >> n_faces >> n_handles)) {
        std::cerr << "cgal_arap: cannot read the header of " << argv[4] << "\n";
        return 1;
    }
    Mesh mesh;
    std::vector<Vertex> vertices(n_vertices);
    for (std::size_t i = 0; i < n_vertices; ++i) {
        double x, y, z;
        in >> x >> y >> z;
        vertices[i] = mesh.add_vertex(Point(x, y, z));
    }
    for (std::size_t f = 0; f < n_faces; ++f) {
        std::size_t a, b, c;
        in >> a >> b >> c;
        if (mesh.add_face(vertices[a], vertices[b], vertices[c]) == Mesh::null_face()) {
            std::cerr << "cgal_arap: face " << f << " is not manifold\n";
            return 1;
        }
    }
    std::vector<Handle> handles(n_handles);
    for (Handle &h : handles) {
        double x, y, z;
        in >> h.vertex >> x >> y >> z;
        h.target = Point(x, y, z);
    }
    if (!in) {
        std::cerr << "cgal_arap: " << argv[4] << " is truncated\n";
        return 1;
    }
    if (algorithm == "original")
        return run<CGAL::ORIGINAL_ARAP>(mesh, handles, iterations, repeats, argv[5]);
    if (algorithm == "rims")
        return run<CGAL::SPOKES_AND_RIMS>(mesh, handles, iterations, repeats, argv[5]);
    if (algorithm == "sre")
        return run<CGAL::SRE_ARAP>(mesh, handles, iterations, repeats, argv[5]);
    std::cerr << "cgal_arap: unknown algorithm " << algorithm << "\n";
    return 2;
}
